"""Every real capture in ../shared/data/natnet decodes to the values its README
(and natnet.md §3.7) documents, and consumes exactly its stated length."""

from __future__ import annotations

import hashlib
import re
import struct

import pytest
from fleetctl_adapters.natnet import (
    DecodeError,
    decode_echo_request,
    decode_echo_response,
    decode_frame,
    decode_model_definitions,
    decode_sender,
    decode_server_info,
    split_header,
)
from natnet_helpers import NATNET_DATA, OPTIRX, V3, V3_DEV


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def test_fixtures_are_the_documented_files():
    readme = (NATNET_DATA / "README.md").read_text()
    listed = re.findall(r"^\s+([0-9a-f]{64})\s+(\S+\.bin)$", readme, re.M)
    assert len(listed) == 25
    for digest, rel in listed:
        assert hashlib.sha256((NATNET_DATA / rel).read_bytes()).hexdigest() == digest, rel


@pytest.mark.parametrize("rel, msg_id, size", [
    ("python_natnet/test_data/serverinfo_packet_v3.bin", 1, 283),
    ("python_natnet/test_data/connect_packet_v3.bin", 0, 268),
    ("python_natnet/test_data/discovery_packet_v3.bin", 14, 268),
    ("python_natnet/test_data/requestmodeldef_packet_v3.bin", 4, 4),
    ("python_natnet/test_data/modeldef_packet_v3.bin", 5, 249),
    ("python_natnet/test_data/mocapframe_packet_v3.bin", 7, 336),
    ("python_natnet/test_data/mocapframe_packet_occluded_v3.bin", 7, 365),
    ("python_natnet/test_data/echorequest_packet_v3.bin", 12, 12),
    ("python_natnet/test_data/echoresponse_packet_v3.bin", 13, 20),
    ("python_natnet_dev/test_data/serverinfo_packet_v2.bin", 1, 268),
    ("python_natnet_dev/test_data/connect_packet_v2.bin", 0, 268),
    ("python_natnet_dev/test_data/modeldef_packet_v2.bin", 5, 2088),
    ("python_natnet_dev/test_data/mocapframe_packet_v2.bin", 7, 3061),
    ("python_natnet_dev/test_data/modeldef_packet_skeleton_v3.bin", 5, 1670),
    ("python_natnet_dev/test_data/modeldef_packet_v3_2.bin", 5, 511),
    ("natnet-decode_optirx/tests/data/frame-motive-1.5.0-001.bin", 7, 325),
    ("natnet-decode_optirx/tests/data/frame-motive-1.7.2-001.bin", 7, 343),
    ("natnet-decode_optirx/tests/data/frame-motive-1.9.0-002.bin", 7, 319),
])
def test_header_matches_the_datagram_length(rel, msg_id, size):
    data = (NATNET_DATA / rel).read_bytes()
    assert len(data) == size
    assert split_header(data) == (msg_id, size - 4)


# ------------------------------------------------------------------ NatNet 3.0 (Motive 2.1)


def test_v3_server_info():
    info = decode_server_info((V3 / "serverinfo_packet_v3.bin").read_bytes())
    assert info.app_name == "Motive"  # the uninitialised bytes after the NUL are cut
    assert info.app_version == (2, 1, 0, 0)
    assert info.natnet_version == (3, 0, 0, 0)
    assert info.clock_frequency == 3_312_787
    assert info.data_port == 1511
    assert info.is_multicast is True
    assert info.multicast_group == "239.255.42.99"


@pytest.mark.parametrize("name", ["connect_packet_v3.bin", "discovery_packet_v3.bin"])
def test_v3_client_sender(name):
    sender = decode_sender((V3 / name).read_bytes())
    assert (sender.name, sender.app_version, sender.natnet_version) == \
        ("NatNetLib", (3, 0, 0, 0), (3, 0, 0, 0))
    assert sender.bitstream is None  # a bare 264-byte sSender


def test_v3_echo_pair():
    assert decode_echo_request((V3 / "echorequest_packet_v3.bin").read_bytes()) == 278554190
    echo = decode_echo_response((V3 / "echoresponse_packet_v3.bin").read_bytes())
    assert echo == (278554190, 1416498545924)


def test_v3_model_definitions():
    defs = decode_model_definitions((V3 / "modeldef_packet_v3.bin").read_bytes(), (3, 0))
    assert defs.complete and defs.dataset_count == 3
    (rb,) = defs.rigid_bodies
    assert (rb.name, rb.id, rb.parent_id, rb.offset) == ("RaceQuad", 2, -1, (0.0, 0.0, 0.0))
    assert len(rb.marker_offsets) == 5 and rb.marker_labels == (0, 0, 0, 0, 0)
    assert rb.rotation is None and rb.marker_names == ()
    assert [(m.name, m.marker_names) for m in defs.marker_sets] == [
        ("RaceQuad", tuple(f"Marker{k}" for k in range(1, 6))),
        ("all", tuple(f"RaceQuad_{k}" for k in range(1, 6))),
    ]
    assert defs.names_by_id() == {2: "RaceQuad"}


def test_v3_frame_162734_as_annotated():
    frame = decode_frame((V3 / "mocapframe_packet_v3.bin").read_bytes(), (3, 0))
    assert frame.frame_number == 162734 and frame.size == 336
    assert frame.marker_sets == ()
    others = frame.other_markers
    assert len(others) == 5
    assert [round(v, 4) for v in others[0]] == [0.1272, 1.5050, -0.8858]
    (rb,) = frame.rigid_bodies
    assert rb.id == 2
    assert [round(v, 6) for v in rb.position] == [0.174447, 1.447131, -0.734304]
    assert [round(v, 6) for v in rb.orientation] == [-0.054594, 0.509948, 0.043704, -0.857358]
    assert round(rb.mean_error, 6) == 0.000515
    assert rb.params == 1 and rb.tracking_valid and rb.markers is None
    assert frame.skeletons == ()
    labeled = frame.labeled_markers
    assert len(labeled) == 6
    assert labeled[0].id == 131073 == 2 << 16 | 1
    assert (labeled[0].model_id, labeled[0].marker_id) == (2, 1)
    assert round(labeled[0].size, 4) == 0.0214 and round(labeled[0].residual, 6) == 0.000207
    assert [m.model_id for m in labeled[:5]] == [2] * 5
    assert [m.params for m in labeled[:5]] == [10] * 5
    assert (labeled[5].id, labeled[5].params) == (50007, 18)
    assert frame.force_plates == () and frame.devices == ()
    assert (frame.timecode, frame.timecode_subframe) == (0, 0)
    assert frame.timestamp == 1356.1166666666666
    assert frame.mid_exposure_ticks == 1416497730518
    assert frame.data_received_ticks == 1416497745808
    assert frame.transmit_ticks == 1416497748722
    assert frame.params == 0 and frame.software_latency is None
    assert frame.precision_seconds is None


def test_v3_occluded_frame_269007():
    frame = decode_frame((V3 / "mocapframe_packet_occluded_v3.bin").read_bytes(), (3, 0))
    assert frame.frame_number == 269007 and frame.size == 365
    assert [(m.name, len(m.positions)) for m in frame.marker_sets] == [("FakeTree", 5), ("all", 5)]
    (rb,) = frame.rigid_bodies
    assert rb.id == 7 and rb.tracking_valid
    assert len(frame.labeled_markers) == 4  # one marker of the body occluded


# ------------------------------------------------------------------ NatNet 2.10 (Motive 1.10)


def test_v2_10_server_info_has_no_clock():
    info = decode_server_info((V3_DEV / "serverinfo_packet_v2.bin").read_bytes())
    assert (info.app_name, info.app_version, info.natnet_version) == \
        ("Motive", (1, 10, 0, 0), (2, 10, 0, 0))
    assert info.clock_frequency is None and info.multicast_group is None


def test_v2_10_client_sender():
    sender = decode_sender((V3_DEV / "connect_packet_v2.bin").read_bytes())
    assert (sender.name, sender.app_version[:2], sender.natnet_version[:2]) == \
        ("NatNetLib", (2, 10), (2, 10))


def test_v2_10_model_definitions():
    defs = decode_model_definitions((V3_DEV / "modeldef_packet_v2.bin").read_bytes(), (2, 10))
    assert defs.complete and defs.dataset_count == 5
    assert [(rb.name, rb.id) for rb in defs.rigid_bodies] == [("RigidBody 1", 1)]
    (sk,) = defs.skeletons
    assert (sk.name, sk.id, len(sk.bones)) == ("Karlie", 4, 21)
    assert [(b.name, b.id, b.parent_id) for b in sk.bones[:3]] == [
        ("Karlie_Hip", 1, 0), ("Karlie_Ab", 2, 1), ("Karlie_Chest", 3, 2)]
    assert [(m.name, len(m.marker_names)) for m in defs.marker_sets] == [
        ("RigidBody 1", 3), ("Karlie", 37), ("all", 40)]


def test_v2_10_frame_109238_untracked_body_with_pose():
    frame = decode_frame((V3_DEV / "mocapframe_packet_v2.bin").read_bytes(), (2, 10))
    assert frame.frame_number == 109238 and frame.size == 3061
    assert len(frame.marker_sets) == 3 and len(frame.other_markers) == 4
    (rb,) = frame.rigid_bodies
    assert rb.id == 1 and rb.params == 0 and not rb.tracking_valid
    assert rb.mean_error == 0.0
    assert [round(v, 3) for v in rb.position] == [1.380, 1.215, 1.624]  # still non-zero
    assert len(rb.markers) == 3
    (sk,) = frame.skeletons
    assert sk.id == 4 and len(sk.bones) == 21
    assert sk.bones[0].id == 262145 == 4 << 16 | 1
    assert len(frame.labeled_markers) == 44
    assert frame.force_plates == () and frame.devices == ()
    assert round(frame.software_latency, 3) == 1.249
    assert round(frame.timestamp, 4) == 910.3167
    assert frame.mid_exposure_ticks is None  # no hardware stamps before 3.0


def test_v3_skeleton_model_definitions():
    defs = decode_model_definitions((V3_DEV / "modeldef_packet_skeleton_v3.bin").read_bytes(), (3, 0))
    assert defs.complete and defs.rigid_bodies == ()
    (sk,) = defs.skeletons
    assert (sk.name, sk.id, len(sk.bones)) == ("Skeleton 002", 3, 21)
    assert [(m.name, len(m.marker_names)) for m in defs.marker_sets] == [
        ("Skeleton 002", 37), ("all", 37)]


def test_v3_model_definitions_with_cameras():
    defs = decode_model_definitions((V3_DEV / "modeldef_packet_v3_2.bin").read_bytes(), (3, 0))
    assert defs.complete
    (rb,) = defs.rigid_bodies
    assert (rb.name, rb.id, len(rb.marker_offsets)) == ("crossbow", 54, 7)
    assert [m.name for m in defs.marker_sets] == ["crossbow", "all"]
    assert sorted(c.name for c in defs.cameras) == [f"Prime 13 #2810{k}" for k in range(5, 9)]
    assert all(2.5 < c.position[1] < 2.7 for c in defs.cameras)  # a Y-up scene


# ------------------------------------------------------------------ NatNet 2.5, 2.7, 2.9


@pytest.mark.parametrize("motive, natnet", [("1.5.0", (2, 5)), ("1.7.2", (2, 7)), ("1.9.0", (2, 9))])
def test_v2_ping_responses(motive, natnet):
    info = decode_server_info((OPTIRX / f"frame-motive-{motive}-000.bin").read_bytes())
    assert info.app_name == "NatNetLib"
    assert info.natnet_version == (*natnet, 0, 0)
    assert info.clock_frequency is None


@pytest.mark.parametrize("k, number", [(1, 92881), (2, 92882)])
def test_v2_5_frames(k, number):
    frame = decode_frame((OPTIRX / f"frame-motive-1.5.0-00{k}.bin").read_bytes(), (2, 5))
    assert frame.frame_number == number and frame.size == 325
    assert [(m.name, len(m.positions)) for m in frame.marker_sets] == [("Rigid Body 1", 3), ("all", 3)]
    assert len(frame.other_markers) == 2
    (rb,) = frame.rigid_bodies
    assert rb.id == 1 and len(rb.markers) == 3 and rb.params is None  # no params before 2.6
    assert len(frame.labeled_markers) == 3
    assert frame.software_latency is not None
    assert frame.timestamp is None and frame.params is None


@pytest.mark.parametrize("k, number", [(1, 411213), (2, 411214)])
def test_v2_7_frames(k, number):
    frame = decode_frame((OPTIRX / f"frame-motive-1.7.2-00{k}.bin").read_bytes(), (2, 7))
    assert frame.frame_number == number and frame.size == 343
    assert [m.name for m in frame.marker_sets] == ["Rigid Body 1", "all"]
    (rb,) = frame.rigid_bodies
    assert rb.id == 1 and rb.tracking_valid and len(rb.markers) == 3
    assert len(frame.labeled_markers) == 3
    assert round(frame.timestamp, 3) in (3426.775, 3426.783)
    assert frame.software_latency == _f32(frame.timestamp)  # the "latency" is the timestamp


@pytest.mark.parametrize("k, number", [(1, 11823217), (2, 11823218)])
def test_v2_9_frames(k, number):
    frame = decode_frame((OPTIRX / f"frame-motive-1.9.0-00{k}.bin").read_bytes(), (2, 9))
    assert frame.frame_number == number and frame.size == 319
    assert [(m.name, len(m.positions)) for m in frame.marker_sets] == [("Triangle", 3), ("all", 3)]
    assert frame.other_markers == ()
    (rb,) = frame.rigid_bodies
    assert rb.id == 2 and rb.tracking_valid
    assert len(frame.labeled_markers) == 3
    # 2.9: a force-plate count (0) right before the 26-byte 2.x suffix, and no devices yet
    assert frame.force_plates == () and frame.sections[5] == frame.size - 4 - 26
    assert frame.raw[frame.sections[5]:frame.sections[5] + 4] == bytes(4)
    assert frame.sections[6] is None and frame.devices == ()
    assert frame.software_latency == _f32(frame.timestamp)


# ------------------------------------------------------------------ exact length


FRAMES = [
    (V3 / "mocapframe_packet_v3.bin", (3, 0)),
    (V3 / "mocapframe_packet_occluded_v3.bin", (3, 0)),
    (V3_DEV / "mocapframe_packet_v2.bin", (2, 10)),
    (OPTIRX / "frame-motive-1.5.0-001.bin", (2, 5)),
    (OPTIRX / "frame-motive-1.7.2-002.bin", (2, 7)),
    (OPTIRX / "frame-motive-1.9.0-001.bin", (2, 9)),
]


@pytest.mark.parametrize("path, version", FRAMES, ids=lambda x: getattr(x, "name", str(x)))
def test_frame_ends_exactly_on_the_end_tag(path, version):
    data = path.read_bytes()
    assert data[-4:] == b"\0\0\0\0"
    assert decode_frame(data, version).size == len(data)
    # a byte more in the payload (header adjusted) is left over after the end tag
    longer = struct.pack("<HH", 7, len(data) - 3) + data[4:] + b"\0"
    with pytest.raises(DecodeError) as err:
        decode_frame(longer, version)
    assert err.value.kind == "wrong_version"
    # a byte less (header adjusted) runs out before the end tag
    shorter = struct.pack("<HH", 7, len(data) - 5) + data[4:-1]
    with pytest.raises(DecodeError) as err:
        decode_frame(shorter, version)
    assert err.value.kind == "truncated"


@pytest.mark.parametrize("path, version", [
    (V3 / "modeldef_packet_v3.bin", (3, 0)),
    (V3_DEV / "modeldef_packet_v2.bin", (2, 10)),
    (V3_DEV / "modeldef_packet_skeleton_v3.bin", (3, 0)),
    (V3_DEV / "modeldef_packet_v3_2.bin", (3, 0)),
], ids=lambda x: getattr(x, "name", str(x)))
def test_model_definitions_use_every_byte(path, version):
    data = path.read_bytes()
    assert decode_model_definitions(data, version).complete
    longer = struct.pack("<HH", 5, len(data) - 3) + data[4:] + b"\0"
    with pytest.raises(DecodeError) as err:
        decode_model_definitions(longer, version)
    assert err.value.kind == "wrong_version"


def test_a_frame_read_with_the_wrong_version_is_rejected():
    data = (V3 / "mocapframe_packet_v3.bin").read_bytes()
    for wrong in [(2, 10), (4, 1)]:
        with pytest.raises(DecodeError):
            decode_frame(data, wrong)
