"""The frame walk: where it finds each section (natnet.md §3.7's annotated real frame),
the rigid bodies it reads in one run, and their grouping into RigidBody objects."""

from __future__ import annotations

import struct

import pytest
from fleetctl_adapters.natnet import decode_frame
from natnet_helpers import V3, build_frame, real_v3_content
from test_natnet_v4 import RICH

SECTION_NAMES = ("marker_sets", "other_markers", "skeletons", "assets", "labeled_markers",
                 "force_plates", "devices")


def test_real_frame_sections_are_counted_where_the_annotated_table_says():
    frame = decode_frame((V3 / "mocapframe_packet_v3.bin").read_bytes(), (3, 0))
    # §3.7: marker sets at 8, other markers 12, skeletons 118, labeled markers 122,
    # force plates 282, devices 286; 3.0 has no assets section
    assert frame.sections == (8, 12, 118, None, 122, 282, 286)


def test_real_frame_body_values_are_the_annotated_bytes():
    raw = (V3 / "mocapframe_packet_v3.bin").read_bytes()
    frame = decode_frame(raw, (3, 0))
    # §3.7: id at 80, position at 84, quaternion at 96, mean error at 112, params at 116
    assert frame.body_values == (struct.unpack_from("<i", raw, 80) + struct.unpack_from("<3f", raw, 84)
                                 + struct.unpack_from("<4f", raw, 96) + struct.unpack_from("<f", raw, 112)
                                 + struct.unpack_from("<H", raw, 116))
    assert frame.body_values[0] == 2 and frame.body_values[-1] == 1  # id 2, tracked


def _bodies(n: int) -> list[dict]:
    """n bodies of distinct, float32-exact values."""
    return [{"id": k + 1, "pos": (k * 0.25, 1.5, -k * 0.125), "quat": (0.0, k * 0.0078125, 0.0, 0.5),
             "error": k * 0.0009765625, "params": k % 2} for k in range(n)]


@pytest.mark.parametrize("n", [0, 1, 2, 8, 100])
def test_rigid_bodies_are_the_encoded_ones_in_order(n):
    content = real_v3_content() | {"bodies": _bodies(n)}
    frame = decode_frame(build_frame(0, content), (4, 0))
    assert len(frame.body_values) == 10 * n
    assert [(b.id, b.position, b.orientation, b.mean_error, b.params, b.markers, b.tracking_valid)
            for b in frame.rigid_bodies] == \
           [(b["id"], b["pos"], b["quat"], b["error"], b["params"], None, b["params"] == 1)
            for b in content["bodies"]]


@pytest.mark.parametrize("minor", [1, 2])
def test_v4_1_sections_point_at_each_count_and_byte_count(minor):
    frame = decode_frame(build_frame(minor, RICH), (4, minor))
    counts = {name: struct.unpack_from("<i", frame.raw, at)[0]
              for name, at in zip(SECTION_NAMES, frame.sections, strict=True)}
    assert counts == {"marker_sets": 2, "other_markers": 1, "skeletons": 1, "assets": 1,
                      "labeled_markers": 1, "force_plates": 1, "devices": 2}
    # each section's body follows its count and byte count; the next count follows the body,
    # with the rigid bodies (count, byte count, 2 × 38 B) between other markers and skeletons
    ends = [at + 8 + struct.unpack_from("<i", frame.raw, at + 4)[0] for at in frame.sections]
    assert ends[0] == frame.sections[1] and ends[1] + 8 + 2 * 38 == frame.sections[2]
    assert ends[2:6] == list(frame.sections[3:7])
    assert ends[6] == frame.size - 54  # then the 4.1+ suffix (§3.2 rows 11-20)


def test_frames_with_and_without_force_plates_agree_on_bodies_and_timing():
    """3.x/4.0 frames with empty force plates and devices are read on a shorter path
    than frames with some: both must give the same bodies and suffix."""
    empty = RICH | {"force_plates": [], "devices": []}
    with_plates = decode_frame(build_frame(0, RICH), (4, 0))
    without = decode_frame(build_frame(0, empty), (4, 0))
    fields = ("frame_number", "body_values", "timecode", "timecode_subframe", "timestamp",
              "mid_exposure_ticks", "data_received_ticks", "transmit_ticks", "params")
    assert [getattr(with_plates, f) for f in fields] == [getattr(without, f) for f in fields]
    assert len(with_plates.force_plates) == 1 and without.force_plates == () == without.devices
    assert without.sections[6] == without.sections[5] + 4 == without.size - 46 - 4
