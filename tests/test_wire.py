"""The binary wire of a distributed run against its documented byte layout
(docs/distributed.md, "The binary layouts"): every expected payload here is built field by
field at the documented offsets, never by the encoder under test."""

import math
import struct

import numpy as np
import pytest

from fleetctl.agents.wire import (BroadcastMsg, FrameMsg, agent_payload, cmd_vel, decode_cmd_vel, decode_command,
                                  decode_row)

IDS = ("R8", "R5", "R1")


def _documented_agent_message() -> bytes:
    """Robot R5 (index 1) at tick 7, held, pose valid, link connected, having heard R8 and R1."""
    out = bytearray(279 + 2 * 14 + len("stale_pose,overrun") + len("world"))
    struct.pack_into("<B", out, 0, 1)
    struct.pack_into("<B", out, 1, 0b0001_0011)  # stopped, pose_valid, link connected
    struct.pack_into("<H", out, 2, 1)
    struct.pack_into("<q", out, 4, 7)
    struct.pack_into("<q", out, 12, 6)
    struct.pack_into("<q", out, 20, 1_700_000_000_123_456_789)
    struct.pack_into("<d", out, 28, 0.07)
    struct.pack_into("<2d", out, 36, 1.5, -2.25)  # z
    struct.pack_into("<2d", out, 52, 0.0, 0.0)  # ν of a held robot
    struct.pack_into("<d", out, 68, 0.5)  # θ
    struct.pack_into("<d", out, 76, 0.0)  # w
    struct.pack_into("<3d", out, 84, 1.4, -2.3, 0.5)  # pose
    struct.pack_into("<2d", out, 108, 1.5, -2.25)  # front
    struct.pack_into("<2d", out, 124, 3.0, 4.0)  # target
    struct.pack_into("<2d", out, 140, 0.1, 0.2)  # nominal
    struct.pack_into("<2d", out, 156, -0.3, 0.4)  # repulsive
    struct.pack_into("<2d", out, 172, 0.0, 0.0)  # u
    struct.pack_into("<d", out, 188, 0.0)  # v
    struct.pack_into("<d", out, 196, 0.0)  # w
    struct.pack_into("<d", out, 204, 0.004)  # pose age
    struct.pack_into("<d", out, 212, 0.0125)  # lateness
    struct.pack_into("<d", out, 220, 0.0003)  # compute
    struct.pack_into("<4d", out, 228, 1.0, 2.0, 0.3, -0.4)  # ref
    struct.pack_into("<d", out, 260, 0.0)  # link age
    struct.pack_into("<d", out, 268, math.nan)  # battery unknown
    struct.pack_into("<B", out, 276, 2)
    struct.pack_into("<Hdi", out, 277, 0, 0.01, 1)
    struct.pack_into("<Hdi", out, 291, 2, 0.02, 2)
    at = 305
    for text in (b"stale_pose,overrun", b"world"):
        out[at] = len(text)
        out[at + 1:at + 1 + len(text)] = text
        at += 1 + len(text)
    assert at == len(out)
    return bytes(out)


ROW = (1.4, -2.3, 0.5, 1.5, -2.25, 3.0, 4.0, 0.1, 0.2, -0.3, 0.4, 0.0, 0.0, 0.0, 0.0, 0.004, 0.0125, 0.0003,
       1.0, 2.0, 0.3, -0.4, 0.0, math.nan)


def test_an_agent_message_is_laid_out_as_documented():
    got = agent_payload(1, 7, 6, 1_700_000_000_123_456_789, 0.07, 0b0001_0011, (1.5, -2.25, 0.0, 0.0, 0.5, 0.0),
                        np.array(ROW), [(0, 0.01, 1), (2, 0.02, 2)], "stale_pose,overrun", "world")
    assert got == _documented_agent_message()


def test_a_documented_agent_message_decodes_to_its_row_and_broadcast():
    data = _documented_agent_message()
    row = decode_row(data, IDS)
    assert (row["id"], row["tick"], row["frame"], row["t"]) == ("R5", 7, 6, 0.07)
    assert row["pose"] == [1.4, -2.3, 0.5] and row["target"] == [3.0, 4.0] and row["ref"] == [1.0, 2.0, 0.3, -0.4]
    assert (row["stopped"], row["pose_valid"], row["saturated"], row["send_failed"]) == (True, True, False, False)
    assert row["link"] == {"connected": True, "lost": False, "motors_enabled": False, "link_age_s": 0.0,
                           "battery_v": None, "detail": "world"}
    assert row["holds"] == ["stale_pose", "overrun"]
    assert row["heard_age_s"] == {"R8": 0.01, "R1": 0.02} and row["heard_lag_ticks"] == {"R8": 1, "R1": 2}
    assert BroadcastMsg.decode(data, IDS) == BroadcastMsg("R5", 7, 0.07, 1_700_000_000_123_456_789, (1.5, -2.25),
                                                          (0.0, 0.0), 0.5, 0.0, True)


@pytest.mark.parametrize("damage", [lambda b: b"\x02" + b[1:], lambda b: b[:-1], lambda b: b + b"\x00",
                                    lambda b: b[:2] + struct.pack("<H", 3) + b[4:]])
def test_an_agent_message_of_another_version_size_or_fleet_is_dropped(damage):
    data = damage(_documented_agent_message())
    assert decode_row(data, IDS) is None
    if data[0] != 1 or data[2] == 3:
        assert BroadcastMsg.decode(data, IDS) is None


def test_the_world_reads_the_command_at_the_documented_offsets():
    """Robot (u16 at 2), tick (i64 at 4), v and w (f64 at 188 and 196): a dry run's command."""
    data = bytearray(_documented_agent_message())
    struct.pack_into("<d", data, 188, 0.25)
    struct.pack_into("<d", data, 196, -1.5)
    assert decode_command(bytes(data), len(IDS)) == (1, 7, 0.25, -1.5)
    assert decode_row(bytes(data), IDS)["v"] == 0.25 and decode_row(bytes(data), IDS)["w"] == -1.5
    shortest = agent_payload(2, 0, 0, 0, 0.0, 0, (0.0,) * 6, ROW, [], "", "")
    assert len(shortest) == 279 and decode_command(shortest, len(IDS)) == (2, 0, 0.0, 0.0)


@pytest.mark.parametrize("damage", [lambda b: b"\x02" + b[1:], lambda b: b[:278], lambda b: b"",
                                    lambda b: b[:2] + struct.pack("<H", 3) + b[4:]])
def test_a_command_of_another_version_too_short_or_of_no_robot_of_the_fleet_is_dropped(damage):
    assert decode_command(damage(_documented_agent_message()), len(IDS)) is None


def test_a_long_link_detail_is_cut_at_a_character_within_255_bytes():
    data = agent_payload(0, 1, 1, 0, 0.01, 0, (0.0,) * 6, ROW, [], "", "é" * 200)
    assert decode_row(data, IDS)["link"]["detail"] == "é" * 127


def test_a_pose_frame_is_laid_out_as_documented():
    pose = np.array([[1.0, 2.0, 0.5], [-1.0, math.nan, 0.0], [0.25, 0.5, -3.0]])
    expected = bytearray(27 + 25 * 3)
    struct.pack_into("<BqdqH", expected, 0, 1, 42, 0.003, 99, 3)
    struct.pack_into("<9d", expected, 27, *pose.ravel())
    struct.pack_into("<3B", expected, 27 + 72, 1, 0, 1)
    got = FrameMsg(42, 0.003, 99, pose, np.array([True, False, True])).encode()
    assert got == bytes(expected)
    back = FrameMsg.decode(bytes(expected), 3)
    assert (back.frame, back.age_s, back.stamp_ns, back.valid.tolist()) == (42, 0.003, 99, [True, False, True])
    np.testing.assert_array_equal(back.pose, pose)
    assert FrameMsg.decode(bytes(expected), 4) is None  # another fleet's frame


def test_an_agents_stop_is_laid_out_as_documented():
    expected = struct.pack("<B", 1) + struct.pack("<d", 0.25) + struct.pack("<d", -1.5) + struct.pack("<q", 12) \
        + struct.pack("<q", 34)
    assert cmd_vel(0.25, -1.5, 12, 34) == expected
    assert decode_cmd_vel(expected) == (0.25, -1.5, 12, 34)
    assert decode_cmd_vel(b"\x02" + expected[1:]) is None
