"""Key expressions and payloads of a distributed run (docs/distributed.md).

Every payload is one JSON object, UTF-8. Times: ``stamp_ns`` is the sender's wall clock
(``time.time_ns()``), used only to measure delays (exact on one machine; across machines
as good as their clock sync); freshness is judged on the receiver's monotonic clock from
the moment a message arrived plus the age the sender declared, so it needs no clock sync.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any


class Keys:
    """The key expressions under one fleet prefix."""

    def __init__(self, prefix: str):
        self.prefix = prefix
        self.start = f"{prefix}/start"
        self.stop = f"{prefix}/cmd/stop"
        self.events = f"{prefix}/events"
        self.state = f"{prefix}/state"
        self.poses = f"{prefix}/poses"
        self.all_broadcasts = f"{prefix}/agent/*/broadcast"
        self.all_ticks = f"{prefix}/agent/*/tick"
        self.all_cmd_vel = f"{prefix}/cmd_vel/*"
        self.alive = f"{prefix}/alive/**"
        self.alive_agents = f"{prefix}/alive/agent/*"

    def broadcast(self, robot: str) -> str:
        return f"{self.prefix}/agent/{robot}/broadcast"

    def tick(self, robot: str) -> str:
        return f"{self.prefix}/agent/{robot}/tick"

    def cmd_vel(self, robot: str) -> str:
        return f"{self.prefix}/cmd_vel/{robot}"

    def alive_token(self, role: str, name: str) -> str:
        return f"{self.prefix}/alive/{role}/{name}"

    def robot_of(self, key: str) -> str:
        """The robot id in ``…/cmd_vel/<id>`` or ``…/agent/<id>/<what>``."""
        return str(key)[len(self.prefix) + 1:].split("/")[1]


def num(x: Any) -> float:
    """A JSON number (None for NaN) back to a float."""
    return math.nan if x is None else float(x)


def jnum(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def jvec(v: Sequence[float]) -> list[float | None]:
    return [jnum(c) for c in v]


def dumps(obj: Mapping) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def loads(data: bytes) -> dict | None:
    """A payload's object, or None for one that is not a JSON object."""
    try:
        obj = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return None
    return obj if isinstance(obj, dict) else None


@dataclass(frozen=True)
class FrameMsg:
    """``<prefix>/poses``: one pose frame of the whole fleet, published once per frame.

    frame: the grid tick in a dry run (−1 before the start), the source's frame number in
    the lab; age_s: age of the capture when published, s; stamp_ns: publish time (sender's
    wall ns); poses: {robot id: (x, y, theta, valid)}, wheel-axis pose, m and rad, control
    frame. Every agent takes its own pose, its neighbours' positions and what it senses
    within d + w from it, as it would from the mocap itself.
    """

    frame: int
    age_s: float
    stamp_ns: int
    poses: dict[str, tuple[float, float, float, bool]]

    def encode(self) -> bytes:
        return dumps({"frame": self.frame, "age_s": self.age_s, "stamp_ns": self.stamp_ns,
                      "poses": {k: [jnum(x), jnum(y), jnum(th), bool(ok)] for k, (x, y, th, ok) in self.poses.items()}})

    @classmethod
    def decode(cls, data: bytes) -> FrameMsg | None:
        o = loads(data)
        try:
            poses = {str(k): (num(v[0]), num(v[1]), num(v[2]), bool(v[3])) for k, v in o["poses"].items()}
            return cls(int(o["frame"]), float(o["age_s"]), int(o["stamp_ns"]), poses)
        except (TypeError, KeyError, ValueError, IndexError, AttributeError):
            return None


@dataclass(frozen=True)
class BroadcastMsg:
    """``<prefix>/agent/<id>/broadcast``: what one agent publishes every tick.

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

    def encode(self) -> bytes:
        return dumps({"id": self.robot, "tick": self.tick, "t": self.t, "stamp_ns": self.stamp_ns,
                      "z": jvec(self.z), "nu": jvec(self.nu), "theta": jnum(self.theta), "w": jnum(self.w),
                      "held": self.held})

    @classmethod
    def decode(cls, data: bytes) -> BroadcastMsg | None:
        o = loads(data)
        try:
            return cls(str(o["id"]), int(o["tick"]), float(o["t"]), int(o["stamp_ns"]),
                       (num(o["z"][0]), num(o["z"][1])), (num(o["nu"][0]), num(o["nu"][1])),
                       num(o["theta"]), num(o["w"]), bool(o["held"]))
        except (TypeError, KeyError, ValueError, IndexError, AttributeError):
            return None


def cmd_vel(v: float, w: float, tick: int, stamp_ns: int) -> bytes:
    """``<prefix>/cmd_vel/<id>``: a robot's command, m/s and rad/s (the world's loopback link)."""
    return dumps({"v": float(v), "w": float(w), "tick": tick, "stamp_ns": stamp_ns})


def tick_payload(robot: str, row: Mapping[str, Any]) -> bytes:
    """``<prefix>/agent/<id>/tick``: one agent's row of the tick (for the recorder and the
    watch). Its numbers are plain floats; an unknown one is written ``NaN`` (as Python's
    json and JSON5 read it), which keeps the agent's tick cheap."""
    return json.dumps({"id": robot, **row}, separators=(",", ":")).encode()
