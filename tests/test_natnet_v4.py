"""NatNet 4.0, 4.1 and 4.2 frames and model definitions, built by the test-side
encoder from natnet.md's byte tables (no public 4.x capture exists, §7)."""

from __future__ import annotations

import struct

import pytest
from fleetctl_adapters.natnet import DecodeError, decode_frame, decode_model_definitions
from natnet_helpers import V3, build_frame, build_model_definitions, real_v3_content

# Values exactly representable in float32, so decoded values compare with ==.
RICH = {
    "frame_number": 4242,
    "marker_sets": [("robot", [(0.5, 1.0, -0.25), (0.75, 1.0, -0.5)]), ("all", [(0.5, 1.0, -0.25)])],
    "other_markers": [(1.5, 0.0, 2.0)],
    "bodies": [
        {"id": 3, "pos": (1.0, 0.125, -2.0), "quat": (0.0, 0.5, 0.0, 0.75), "error": 0.0009765625,
         "params": 1},
        {"id": 9, "pos": (-1.5, 0.125, 0.5), "quat": (0.0, 0.0, 0.0, 1.0), "error": 0.0, "params": 0},
    ],
    "skeletons": [(5, [{"id": 5 << 16 | 1, "pos": (0.0, 1.0, 0.0), "quat": (0.0, 0.0, 0.0, 1.0),
                        "error": 0.5, "params": 1}])],
    "assets": [{"id": 77,
                "bodies": [{"id": 1, "pos": (0.25, 0.5, 0.75), "quat": (0.5, 0.5, 0.5, 0.5),
                            "error": 0.25, "params": 1}],
                "markers": [{"id": 2, "pos": (1.0, 2.0, 3.0), "size": 0.015625, "params": 4,
                             "residual": 0.125}]}],
    "labeled": [{"id": 3 << 16 | 1, "pos": (0.5, 1.0, -0.25), "size": 0.0234375, "params": 10,
                 "residual": 0.0001220703125}],
    "force_plates": [(1, [[1.0, 2.0, 3.0], [4.0]])],
    "devices": [(2, [[0.5]]), (3, [])],
    "timecode": 12345, "subframe": 6, "timestamp": 42.5,
    "mid": 10_000_000, "received": 10_045_000, "transmit": 10_053_000,
    "precision_s": 1_700_000_000, "precision_frac": 123_456_789, "params": 0x02,
}


def test_v4_0_is_the_3x_layout_byte_for_byte():
    """4.0 has the 3.x frame layout: the real 3.0 frame, re-encoded as 4.0, is identical."""
    real = (V3 / "mocapframe_packet_v3.bin").read_bytes()
    assert build_frame(0, real_v3_content()) == real
    assert decode_frame(real, (4, 0)) == decode_frame(real, (3, 0))._replace(version=(4, 0, 0, 0))


@pytest.mark.parametrize("minor", [1, 2])
def test_v4_1_plus_real_content_size_and_values(minor):
    """§3.6: the real frame's content in 4.1+ is a 376-byte payload."""
    content = real_v3_content()
    content.update(precision_s=7, precision_frac=8)
    packet = build_frame(minor, content)
    assert struct.unpack_from("<H", packet, 2)[0] == 376 == 78 + 12 * 5 + 38 + 26 * 6 + 44
    ours = decode_frame(packet, (4, minor))
    v3 = decode_frame((V3 / "mocapframe_packet_v3.bin").read_bytes(), (3, 0))
    assert ours.size == len(packet)
    assert ours.rigid_bodies == v3.rigid_bodies
    assert ours.labeled_markers == v3.labeled_markers
    assert ours.other_markers == v3.other_markers
    assert (ours.mid_exposure_ticks, ours.data_received_ticks, ours.transmit_ticks, ours.timestamp) == \
        (1416497730518, 1416497745808, 1416497748722, 1356.1166666666666)
    assert (ours.precision_seconds, ours.precision_fraction, ours.params) == (7, 8, 0)
    assert ours.assets == ()
    assert ours.section_bytes == {"marker_sets": 0, "other_markers": 60, "skeletons": 0,
                                  "assets": 0, "labeled_markers": 156, "force_plates": 0,
                                  "devices": 0}


@pytest.mark.parametrize("minor", [0, 1, 2])
def test_every_section_decodes(minor):
    content = dict(RICH)
    if minor == 0:
        content.pop("assets")  # no assets section before 4.1
    frame = decode_frame(build_frame(minor, content), (4, minor))
    assert frame.frame_number == 4242
    assert [(m.name, m.positions) for m in frame.marker_sets] == \
        [(n, tuple(ps)) for n, ps in RICH["marker_sets"]]
    assert frame.other_markers == ((1.5, 0.0, 2.0),)
    assert [(b.id, b.position, b.orientation, b.mean_error, b.tracking_valid)
            for b in frame.rigid_bodies] == \
        [(3, (1.0, 0.125, -2.0), (0.0, 0.5, 0.0, 0.75), 0.0009765625, True),
         (9, (-1.5, 0.125, 0.5), (0.0, 0.0, 0.0, 1.0), 0.0, False)]
    (sk,) = frame.skeletons
    assert sk.id == 5 and [b.id for b in sk.bones] == [5 << 16 | 1]
    (lm,) = frame.labeled_markers
    assert (lm.model_id, lm.marker_id, lm.size, lm.params, lm.residual) == \
        (3, 1, 0.0234375, 10, 0.0001220703125)
    assert [(p.id, p.channels) for p in frame.force_plates] == [(1, ((1.0, 2.0, 3.0), (4.0,)))]
    assert [(d.id, d.channels) for d in frame.devices] == [(2, ((0.5,),)), (3, ())]
    assert (frame.timecode, frame.timecode_subframe, frame.timestamp) == (12345, 6, 42.5)
    assert frame.tracked_models_changed and not frame.is_recording
    if minor == 0:
        assert frame.assets == () and frame.precision_seconds is None
        assert frame.section_bytes is None
        return
    (asset,) = frame.assets
    assert asset.id == 77
    assert [(b.id, b.position, b.orientation, b.params) for b in asset.rigid_bodies] == \
        [(1, (0.25, 0.5, 0.75), (0.5, 0.5, 0.5, 0.5), 1)]
    assert [(m.id, m.position, m.size, m.params, m.residual) for m in asset.markers] == \
        [(2, (1.0, 2.0, 3.0), 0.015625, 4, 0.125)]
    assert (frame.precision_seconds, frame.precision_fraction) == (1_700_000_000, 123_456_789)
    # byte counts from the tables: name+NUL+count+12/marker; 38/bone + 8; ...
    assert frame.section_bytes == {
        "marker_sets": (6 + 4 + 24) + (4 + 4 + 12), "other_markers": 12,
        "skeletons": 8 + 38, "assets": 8 + 38 + 4 + 26, "labeled_markers": 26,
        "force_plates": 8 + (4 + 12) + (4 + 4), "devices": (8 + 4 + 4) + 8,
    }


def test_v4_1_wrong_rigid_body_byte_count_is_a_version_mismatch():
    packet = bytearray(build_frame(1, real_v3_content()))
    # the rigid-body byte count follows: frame number, 2 empty-ish sections (8+0, 8+60), count
    offset = 4 + 4 + 8 + (8 + 60) + 4
    assert struct.unpack_from("<ii", packet, offset - 4) == (1, 38)
    struct.pack_into("<i", packet, offset, 40)
    with pytest.raises(DecodeError) as err:
        decode_frame(bytes(packet), (4, 1))
    assert err.value.kind == "wrong_version"


def test_v4_1_section_byte_count_past_the_end_is_truncated():
    packet = bytearray(build_frame(1, RICH))
    struct.pack_into("<i", packet, 4 + 4 + 4, 10_000)  # marker-set bytes
    with pytest.raises(DecodeError) as err:
        decode_frame(bytes(packet), (4, 1))
    assert err.value.kind == "truncated"


def test_a_4_0_frame_read_as_4_1_is_rejected():
    with pytest.raises(DecodeError):
        decode_frame(build_frame(0, real_v3_content()), (4, 1))


def test_a_section_is_skipped_by_its_byte_count_without_being_parsed():
    """A 4.1 skeleton section whose body is nonsense still lets the rigid bodies
    through (the fast path skips it by its byte count); reading it is an error."""
    packet = bytearray(build_frame(1, RICH))
    sk = 4 + 4 + (8 + 54) + (8 + 12) + (8 + 76)  # header, frame number, sets, others, bodies
    assert struct.unpack_from("<iiii", packet, sk) == (1, 46, 5, 1)  # count, bytes, id, bones
    struct.pack_into("<i", packet, sk + 12, 1000)  # 1000 bones cannot fit in 46 bytes
    frame = decode_frame(bytes(packet), (4, 1))
    assert [b.id for b in frame.rigid_bodies] == [3, 9]
    assert frame.transmit_ticks == 10_053_000
    with pytest.raises(DecodeError):
        frame.skeletons


# ------------------------------------------------------------------ model definitions

MARKERS = [((0.5, 0.0, 0.25), 0, "M1"), ((-0.5, 0.0, 0.25), 7, "M2")]


@pytest.mark.parametrize("minor", [0, 1, 2])
def test_rigid_body_descriptions_v4(minor):
    rotation = (0.0, 0.5, 0.0, 0.75)
    packet = build_model_definitions(minor, [
        ("rigid_body", "amigo1", 11, -1, (0.0, 0.0, 0.0), rotation, MARKERS),
        ("marker_set", "amigo1", ["M1", "M2"]),
        ("camera", "Prime 13 #1", (1.0, 2.5, -3.0), (0.0, 0.0, 0.0, 1.0)),
        ("rigid_body", "amigo2", 12, -1, (0.25, 0.0, 0.0), rotation, []),
    ])
    defs = decode_model_definitions(packet, (4, minor))
    assert defs.complete and defs.dataset_count == 4
    assert defs.names_by_id() == {11: "amigo1", 12: "amigo2"}
    rb = defs.rigid_bodies[0]
    assert rb.parent_id == -1
    assert rb.marker_offsets == ((0.5, 0.0, 0.25), (-0.5, 0.0, 0.25))
    assert rb.marker_labels == (0, 7) and rb.marker_names == ("M1", "M2")
    assert rb.rotation == (rotation if minor >= 2 else None)  # the 4.2 description quaternion
    assert [c.name for c in defs.cameras] == ["Prime 13 #1"]
    assert defs.marker_sets[0].marker_names == ("M1", "M2")


def test_v4_2_descriptions_read_as_4_1_are_misread():
    """Without the 4.2 quaternion the offsets shift: the layout must follow the version."""
    packet = build_model_definitions(2, [
        ("rigid_body", "amigo1", 11, -1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), MARKERS)])
    assert decode_model_definitions(packet, (4, 2)).rigid_bodies[0].marker_names == ("M1", "M2")
    misread = decode_model_definitions(packet, (4, 1))
    assert not misread.complete or misread.rigid_bodies[0].marker_names != ("M1", "M2")


def test_v4_1_unknown_dataset_type_is_skipped_by_its_byte_count():
    packet = build_model_definitions(1, [
        ("raw", 42, b"\x01\x02\x03 whatever a newer Motive sends"),
        ("rigid_body", "amigo3", 13, -1, (0.0, 0.0, 0.0), None, []),
    ])
    defs = decode_model_definitions(packet, (4, 1))
    assert defs.complete and defs.names_by_id() == {13: "amigo3"}


def test_v4_1_dataset_longer_than_we_parse_is_still_skipped():
    """A known type with extra trailing bytes (a newer minor): skip by the byte count."""
    rb = build_model_definitions(1, [("rigid_body", "amigo4", 14, -1, (0, 0, 0), None, [])])
    body = rb[4 + 4 + 8:] + b"\xff" * 6
    packet = struct.pack("<HHiii", 5, 4 + 8 + len(body) + 8 + len(body), 2, 1, len(body)) + body + \
        struct.pack("<ii", 1, len(body)) + body
    defs = decode_model_definitions(packet, (4, 1))
    assert [d.id for d in defs.rigid_bodies] == [14, 14]


def test_before_4_1_an_unknown_dataset_type_stops_parsing_and_keeps_what_was_read():
    head = build_model_definitions(0, [("rigid_body", "amigo1", 11, -1, (0, 0, 0), None, [])])
    payload = struct.pack("<i", 2) + head[8:] + struct.pack("<i", 42) + b"junk"
    packet = struct.pack("<HH", 5, len(payload)) + payload
    defs = decode_model_definitions(packet, (4, 0))
    assert not defs.complete and defs.names_by_id() == {11: "amigo1"}
