"""Side by side with the PyPI peer ``natnet==0.3.0`` on the real NatNet 3.0
captures (natnet.md §8.2): the same bytes, the same values, compared exactly.

Only the 3.x fields where the peer is right are compared; on 2.x and 4.1+ it is
known to misread the suffix (natnet.md §8).
"""

from __future__ import annotations

import natnet
import pytest
from fleetctl_adapters.natnet import (
    decode_frame,
    decode_model_definitions,
    decode_server_info,
)
from natnet.packet_buffer import PacketBuffer
from natnet_helpers import REAL_V3_FRAMES, V3, V3_DEV


def _peer(cls, packet: bytes, msg_id: int, version: tuple[int, int, int, int]):
    buf = PacketBuffer(packet)
    got_id, size = buf.read_uint16(), buf.read_uint16()
    assert got_id == msg_id and size == len(packet) - 4
    return cls.read_from_buffer(buf, natnet.Version(*version))


@pytest.mark.parametrize("name", REAL_V3_FRAMES)
def test_rigid_bodies_and_stamps_match_peer(name):
    packet = (V3 / name).read_bytes()
    ours = decode_frame(packet, (3, 0))
    theirs = _peer(natnet.DataFrame, packet, 7, (3, 0, 0, 0))
    assert ours.rigid_bodies  # something to compare
    assert [(b.id, b.position, b.orientation, b.tracking_valid, b.mean_error)
            for b in ours.rigid_bodies] == \
           [(b.id_num, b.pos, b.rot, b.tracking_valid, b.marker_error) for b in theirs.rigid_bodies]
    assert ours.frame_number == theirs.prefix.frame_number
    s = theirs.suffix
    assert ours.mid_exposure_ticks == s.stamp_camera_mid_exposure
    assert ours.data_received_ticks == s.stamp_data_received
    assert ours.transmit_ticks == s.stamp_transmit
    assert (ours.timestamp, ours.timecode, ours.timecode_subframe, ours.params) == \
        (s.timestamp, s.timecode, s.timecode_sub, s.param)


@pytest.mark.parametrize("name", REAL_V3_FRAMES)
def test_markers_match_peer(name):
    packet = (V3 / name).read_bytes()
    ours = decode_frame(packet, (3, 0))
    theirs = _peer(natnet.DataFrame, packet, 7, (3, 0, 0, 0))
    assert [(m.id, m.position, m.size, m.params, m.residual) for m in ours.labeled_markers] == \
        [(m.id_num, m.pos, m.size, m.param, m.residual) for m in theirs.labeled_markers]
    assert [(m.name, m.positions) for m in ours.marker_sets] == \
        [(m.model_name, m.marker_pos_list) for m in theirs.marker_sets]
    assert ours.other_markers == theirs.unlabeled_marker_pos


@pytest.mark.parametrize("path", [V3 / "modeldef_packet_v3.bin", V3_DEV / "modeldef_packet_v3_2.bin"],
                         ids=lambda p: p.name)
def test_rigid_body_descriptions_match_peer(path):
    packet = path.read_bytes()
    ours = decode_model_definitions(packet, (3, 0))
    theirs = _peer(natnet.DataDescriptions, packet, 5, (3, 0, 0, 0))
    # the peer reads the parent id unsigned (natnet.md §6.8): compare the bits
    assert [(d.name, d.id, d.parent_id & 0xFFFFFFFF, d.offset, d.marker_offsets, d.marker_labels)
            for d in ours.rigid_bodies] == \
           [(d.name, d.id_num, d.parent_id, d.pos, tuple(m.pos for m in d.markers),
             tuple(m.active_label for m in d.markers)) for d in theirs.rigid_bodies]
    assert [(m.name, m.marker_names) for m in ours.marker_sets] == \
        [(m.name, tuple(m.marker_names)) for m in theirs.marker_sets]


def test_server_info_matches_peer():
    packet = (V3 / "serverinfo_packet_v3.bin").read_bytes()
    ours = decode_server_info(packet)
    theirs = _peer(natnet.ServerInfo, packet, 1, (3, 0, 0, 0))
    assert ours.app_name == theirs.application_name
    assert str(ours.natnet_version) == str(theirs.nat_net_protocol_version)
