"""What the loop produces each tick, and the events it raises, for every sink.

A sink (recorder, metrics, telemetry, progress) implements any of ``on_start``,
``on_tick``, ``on_event`` and ``on_stop``; the loop calls them in that order.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True, slots=True)
class RunInfo:
    """What a run is: its fleet, the adapters in use and the start time (clock ns)."""

    fleet: Any
    fleet_text: str
    ids: tuple[str, ...]
    roles: tuple[str, ...]
    pose_source: str
    robot_link: str
    dry_run: bool
    start_ns: int
    period_s: float


@dataclass(frozen=True, slots=True)
class TickRecord:
    """One control tick (rows in fleet order). SI units, control frame.

    t: s since start; t_ns: clock ns of the tick; pose: n×3 (x, y, θ of the wheel axis);
    pose_valid: the pose used is fresh and tracked; front, target, nominal, repulsive, u:
    n×2; v (m/s), w (rad/s): the commands sent; stopped: the robot was commanded to stop.
    lateness_s: how late the tick started after its deadline; compute_s: its work time.
    """

    tick: int
    t: float
    t_ns: int
    ref_p: np.ndarray
    ref_v: np.ndarray
    pose: np.ndarray
    pose_valid: np.ndarray
    pose_age_s: np.ndarray
    front: np.ndarray
    distances: np.ndarray  # ‖z_r − z_s‖ for r < s, in np.triu_indices order, m
    target: np.ndarray
    nominal: np.ndarray
    repulsive: np.ndarray
    u: np.ndarray
    v: np.ndarray
    w: np.ndarray
    saturated: np.ndarray
    stopped: np.ndarray
    lateness_s: float
    compute_s: float
    now_ns: int = 0  # clock ns at which the tick's work started
    frame: Any = None  # the PoseFrame the tick used, as the pose source delivered it
    link_status: dict = field(default_factory=dict)  # robot id -> RobotStatus
    send_failed: tuple[str, ...] = ()  # robots whose send raised this tick
    source_status: dict = field(default_factory=dict)  # the pose source's counters


@dataclass(frozen=True, slots=True)
class Event:
    """A safety or lifecycle event: ``kind`` (start, stop, estop, stale_pose, link_lost, ...)."""

    t: float
    kind: str
    reason: str
    robots: tuple[str, ...] = ()
    level: str = "info"
    data: dict = field(default_factory=dict)


class Sink(Protocol):
    def on_start(self, info: RunInfo) -> None: ...
    def on_tick(self, record: TickRecord) -> None: ...
    def on_event(self, event: Event) -> None: ...
    def on_stop(self, reason: str) -> None: ...


def fleet_state(record: TickRecord, info: RunInfo) -> dict:
    """The ``fleetctl.FleetState`` message of a tick (the recording contract)."""
    robots = []
    for k, rid in enumerate(info.ids):
        robots.append(
            {
                "id": rid,
                "role": info.roles[k],
                "pose": {"x": float(record.pose[k, 0]), "y": float(record.pose[k, 1]), "theta": float(record.pose[k, 2])},
                "pose_valid": bool(record.pose_valid[k]),
                "front": _xy(record.front[k]),
                "target": _xy(record.target[k]),
                "nominal": _xy(record.nominal[k]),
                "repulsive": _xy(record.repulsive[k]),
                "u": _xy(record.u[k]),
                "v": float(record.v[k]),
                "w": float(record.w[k]),
                "saturated": bool(record.saturated[k]),
                "stopped": bool(record.stopped[k]),
            }
        )
    return {
        "t": record.t,
        "tick": record.tick,
        "reference": {
            "x": float(record.ref_p[0]),
            "y": float(record.ref_p[1]),
            "vx": float(record.ref_v[0]),
            "vy": float(record.ref_v[1]),
        },
        "robots": robots,
    }


def json_value(obj: Any) -> Any:
    """``json.dumps(default=...)`` for numpy values, arrays, sets and tuples."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (set, tuple)):
        return list(obj)
    return str(obj)


def _xy(a: np.ndarray) -> dict:
    return {"x": float(a[0]), "y": float(a[1])}


_XY = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}, "required": ["x", "y"]}

#: JSON schema of ``/fleet/state`` messages.
FLEET_STATE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "fleetctl.FleetState",
    "type": "object",
    "required": ["t", "tick", "reference", "robots"],
    "properties": {
        "t": {"type": "number", "description": "s since start"},
        "tick": {"type": "integer", "minimum": 0},
        "reference": {
            "type": "object",
            "description": "m(t) (m) and its velocity (m/s), control frame",
            "required": ["x", "y", "vx", "vy"],
            "properties": {k: {"type": "number"} for k in ("x", "y", "vx", "vy")},
        },
        "robots": {
            "type": "array",
            "items": {
                "type": "object",
                "required": [
                    "id", "role", "pose", "pose_valid", "front", "target", "nominal",
                    "repulsive", "u", "v", "w", "saturated", "stopped",
                ],
                "properties": {
                    "id": {"type": "string"},
                    "role": {"enum": ["main_leader", "leader", "follower"]},
                    "pose": {
                        "type": "object",
                        "required": ["x", "y", "theta"],
                        "properties": {k: {"type": "number"} for k in ("x", "y", "theta")},
                    },
                    "pose_valid": {"type": "boolean"},
                    "front": _XY,
                    "target": _XY,
                    "nominal": _XY,
                    "repulsive": _XY,
                    "u": _XY,
                    "v": {"type": "number", "description": "m/s"},
                    "w": {"type": "number", "description": "rad/s"},
                    "saturated": {"type": "boolean"},
                    "stopped": {"type": "boolean"},
                },
            },
        },
    },
}
