"""Key expressions and payloads of a distributed run (docs/distributed.md).

What goes out every tick is binary, a fixed little-endian layout that starts with a
version byte (:data:`VERSION`): the pose frame and each agent's one message (its broadcast
and its row of the tick, whose (v, w) a dry run's world takes as the robot's command); the
layouts are documented byte by byte in docs/distributed.md. The rare messages (start,
events, stop, resume) are one JSON object each, UTF-8. Robots are named on the binary wire
by their index in the fleet file, which every process reads. Times: ``stamp_ns`` is the
sender's wall clock (``time.time_ns()``), used only to measure delays (exact on one
machine; across machines as good as their clock sync); freshness is judged on the
receiver's monotonic clock from the moment a message arrived plus the age the sender
declared, so it needs no clock sync.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np


class Keys:
    """The key expressions under one fleet prefix."""

    def __init__(self, prefix: str):
        self.prefix = prefix
        self.start = f"{prefix}/start"
        self.stop = f"{prefix}/cmd/stop"
        self.events = f"{prefix}/events"
        self.state = f"{prefix}/state"
        self.poses = f"{prefix}/poses"
        self.all_agents = f"{prefix}/agent/*"
        self.all_cmd_vel = f"{prefix}/cmd_vel/*"
        self.alive = f"{prefix}/alive/**"
        self.alive_agents = f"{prefix}/alive/agent/*"

    def agent(self, robot: str) -> str:
        """An agent's one message a tick: its broadcast and its row (:func:`agent_payload`),
        whose (v, w) is also the dry run's command to the world."""
        return f"{self.prefix}/agent/{robot}"

    def cmd_vel(self, robot: str) -> str:
        return f"{self.prefix}/cmd_vel/{robot}"

    def alive_token(self, role: str, name: str) -> str:
        return f"{self.prefix}/alive/{role}/{name}"

    def robot_of(self, key: str) -> str:
        """The robot id in ``…/cmd_vel/<id>`` or ``…/agent/<id>``."""
        return str(key)[len(self.prefix) + 1:].split("/")[1]


def dumps(obj: Mapping) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def loads(data: bytes) -> dict | None:
    """A payload's object, or None for one that is not a JSON object."""
    try:
        obj = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return None
    return obj if isinstance(obj, dict) else None


#: The binary layouts' version: the first byte of every binary payload.
VERSION = 1

_FRAME_HEAD = struct.Struct("<BqdqH")  # version, frame, age_s, stamp_ns, robots
_CMD = struct.Struct("<Bddqq")  # version, v, w, tick, stamp_ns
#: An agent's message: the broadcast (what its listeners decode), then its row of the tick.
_BROADCAST = struct.Struct("<BBHqqqd6d")  # version, flags, robot, tick, frame, stamp_ns, t; z, nu, theta, w
_ROW = struct.Struct("<24d")  # pose, front, target, nominal, repulsive, u, v, w, ages, ref, link
_HEARD = struct.Struct("<Hdi")  # neighbour, age_s, lag_ticks
_AGENT_FIXED = _BROADCAST.size + _ROW.size
#: The shortest agent message: no neighbour heard, both texts empty (three length bytes).
_AGENT_MIN = _AGENT_FIXED + 3
#: What the world reads of an agent's message: robot and tick, then the row's (v, w).
_ROBOT_TICK = struct.Struct("<Hq")
_VW = struct.Struct("<dd")
_VW_AT = _BROADCAST.size + 13 * 8  # the row's 14th number: v, then w

#: The flags byte of an agent's message, bit by bit.
STOPPED, POSE_VALID, SATURATED, SEND_FAILED, LINK_CONNECTED, LINK_LOST, MOTORS_ENABLED = (1 << b for b in range(7))


class FrameMsg(NamedTuple):
    """``<prefix>/poses``: one pose frame of the whole fleet, published once per frame.

    frame: the grid tick in a dry run (−1 before the start), the source's frame number in
    the lab; age_s: age of the capture when published, s; stamp_ns: publish time (sender's
    wall ns); pose: n×3 (x, y, theta), wheel-axis pose, m and rad, control frame, robots in
    fleet-file order; valid: n flags (tracked). Every agent takes its own pose, its
    neighbours' positions and what it senses within d + w from it, as it would from the
    mocap itself.
    """

    frame: int
    age_s: float
    stamp_ns: int
    pose: np.ndarray
    valid: np.ndarray

    def encode(self) -> bytes:
        n = len(self.valid)
        return (_FRAME_HEAD.pack(VERSION, self.frame, self.age_s, self.stamp_ns, n)
                + np.ascontiguousarray(self.pose, dtype="<f8").tobytes() + np.asarray(self.valid, np.uint8).tobytes())

    @classmethod
    def decode(cls, data: bytes, n: int) -> FrameMsg | None:
        """A frame of a fleet of ``n`` robots, or None (another version, size or fleet)."""
        if len(data) != _FRAME_HEAD.size + 25 * n or data[0] != VERSION:
            return None
        _, frame, age_s, stamp_ns, count = _FRAME_HEAD.unpack_from(data)
        if count != n:
            return None
        pose = np.frombuffer(data, "<f8", 3 * n, _FRAME_HEAD.size).reshape(n, 3)
        valid = np.frombuffer(data, np.uint8, n, _FRAME_HEAD.size + 24 * n) != 0
        return cls(frame, age_s, stamp_ns, pose, valid)


class BroadcastMsg(NamedTuple):
    """The head of an agent's message: what its listeners need each tick.

    z: front point, m; nu: the velocity it feeds forward (ν, or u with measured
    feed-forward; 0 while held), m/s; theta: heading, rad; w: commanded turn rate, rad/s;
    tick, t: its tick number and law time, s; stamp_ns: publish time (sender's wall ns);
    held: its robot is commanded to stop.
    """

    robot: str
    tick: int
    t: float
    stamp_ns: int
    z: tuple[float, float]
    nu: tuple[float, float]
    theta: float
    w: float
    held: bool

    @classmethod
    def decode(cls, data: bytes, ids: Sequence[str]) -> BroadcastMsg | None:
        """The broadcast of an agent's message (the row after it is not read), or None."""
        if len(data) < _AGENT_FIXED or data[0] != VERSION:
            return None
        _, flags, j, tick, _, stamp_ns, t, zx, zy, nx, ny, theta, w = _BROADCAST.unpack_from(data)
        if j >= len(ids):
            return None
        return cls(ids[j], tick, t, stamp_ns, (zx, zy), (nx, ny), theta, w, bool(flags & STOPPED))


def agent_payload(robot: int, tick: int, frame: int, stamp_ns: int, t: float, flags: int, broadcast: Sequence[float],
                  row: Sequence[float], heard: Sequence[tuple[int, float, int]], holds: str, detail: str) -> bytes:
    """``<prefix>/agent/<id>``: an agent's one message of tick ``tick`` (docs/distributed.md).

    robot: its index in the fleet file; broadcast: z, nu, theta, w (6 numbers); row: the 24
    numbers of the row in their documented order (NaN: unknown); heard: (neighbour's index,
    age s, lag ticks); holds: comma-separated hold names; detail: the link's."""
    numbers = row.astype("<f8").tobytes() if isinstance(row, np.ndarray) else _ROW.pack(*row)
    if len(numbers) != _ROW.size:
        raise ValueError(f"a row has {_ROW.size // 8} numbers, not {len(numbers) // 8}")
    out = [_BROADCAST.pack(VERSION, flags, robot, tick, frame, stamp_ns, t, *broadcast), numbers, bytes((len(heard),))]
    out += [_HEARD.pack(*h) for h in heard]
    return b"".join((*out, _short_text(holds), _short_text(detail)))


def _short_text(text: str) -> bytes:
    """One length byte, then at most 255 bytes of UTF-8 (cut at a character's start)."""
    raw = text.encode()
    if len(raw) > 255:
        raw = raw[:255].decode(errors="ignore").encode()
    return bytes((len(raw),)) + raw


class RowMsg(NamedTuple):
    """An agent's message as the recorder takes it: the head, the row's 24 numbers as an
    array (in their documented order, NaN: unknown), the neighbours heard (index, age s,
    lag ticks) and the two texts. :meth:`decode` checks the whole layout."""

    robot: int
    tick: int
    frame: int
    stamp_ns: int
    t: float
    flags: int
    broadcast: tuple[float, ...]  # z, nu, theta, w
    numbers: np.ndarray
    heard: list[tuple[int, float, int]]
    holds: str
    detail: str

    @classmethod
    def decode(cls, data: bytes, n: int) -> RowMsg | None:
        """The message of a fleet of ``n`` robots, or None (another version, a layout that
        does not add up to the payload's length, a robot not in the fleet)."""
        try:
            head = _BROADCAST.unpack_from(data)
            if head[0] != VERSION or head[2] >= n:
                return None
            at = _AGENT_FIXED + 1
            heard = [_HEARD.unpack_from(data, at + _HEARD.size * m) for m in range(data[_AGENT_FIXED])]
            at += _HEARD.size * len(heard)
            holds, at = _read_text(data, at)
            detail, at = _read_text(data, at)
        except (struct.error, IndexError, UnicodeDecodeError):
            return None
        if at != len(data) or any(h[0] >= n for h in heard):
            return None
        numbers = np.frombuffer(data, "<f8", _ROW.size // 8, _BROADCAST.size)
        return cls(head[2], head[3], head[4], head[5], head[6], head[1], head[7:], numbers, heard, holds, detail)


def decode_row(data: bytes, ids: Sequence[str]) -> dict | None:
    """An agent's message as its row of the tick (the watch's view), or None."""
    m = RowMsg.decode(data, len(ids))
    if m is None:
        return None
    flags, b, r = m.flags, m.broadcast, m.numbers.tolist()
    return {
        "id": ids[m.robot], "tick": m.tick, "frame": m.frame, "stamp_ns": m.stamp_ns, "t": m.t,
        "broadcast": {"z": list(b[0:2]), "nu": list(b[2:4]), "theta": b[4], "w": b[5]},
        "pose": r[0:3], "front": r[3:5], "target": r[5:7], "nominal": r[7:9],
        "repulsive": r[9:11], "u": r[11:13], "v": r[13], "w": r[14], "pose_age_s": r[15],
        "lateness_s": r[16], "compute_s": r[17], "ref": r[18:22],
        "pose_valid": bool(flags & POSE_VALID), "saturated": bool(flags & SATURATED),
        "stopped": bool(flags & STOPPED), "send_failed": bool(flags & SEND_FAILED),
        "holds": m.holds.split(",") if m.holds else [],
        "heard_age_s": {ids[j]: age for j, age, _ in m.heard}, "heard_lag_ticks": {ids[j]: lag for j, _, lag in m.heard},
        "link": {"connected": bool(flags & LINK_CONNECTED), "lost": bool(flags & LINK_LOST),
                 "motors_enabled": bool(flags & MOTORS_ENABLED), "link_age_s": _or_none(r[22]),
                 "battery_v": _or_none(r[23]), "detail": m.detail},
    }


def _read_text(data: bytes, at: int) -> tuple[str, int]:
    size = data[at]
    return data[at + 1:at + 1 + size].decode(), at + 1 + size


def _or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def decode_command(data: bytes, n: int) -> tuple[int, int, float, float] | None:
    """(robot, tick, v, w) of an agent's message, the command its row carries (what a dry
    run's world reads of it), or None for a payload of another version, too short, or of a
    robot beyond the fleet's ``n``. Only these fields are read: the world decodes no more."""
    if len(data) < _AGENT_MIN or data[0] != VERSION:
        return None
    robot, tick = _ROBOT_TICK.unpack_from(data, 2)
    if robot >= n:
        return None
    return (robot, tick, *_VW.unpack_from(data, _VW_AT))


def cmd_vel(v: float, w: float, tick: int, stamp_ns: int) -> bytes:
    """``<prefix>/cmd_vel/<id>``: a robot's stop when its agent ends, m/s and rad/s (the
    world's loopback link; every tick's command rides in the agent's message)."""
    return _CMD.pack(VERSION, v, w, tick, stamp_ns)


def decode_cmd_vel(data: bytes) -> tuple[float, float, int, int] | None:
    """(v, w, tick, stamp_ns) of a command, or None."""
    if len(data) != _CMD.size or data[0] != VERSION:
        return None
    return _CMD.unpack(data)[1:]
