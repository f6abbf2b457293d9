"""The messages of the fleetctl channels, encoded: the per-tick ones in protobuf from fixed
layouts (:mod:`fleetctl.sinks.protobuf`), the rarer ones in JSON by orjson."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import orjson

from fleetctl.sinks.base import RunInfo, TickRecord
from fleetctl.sinks.protobuf import Layout, string_field
from fleetctl.sinks.state import json_value


def dumps(message: Any) -> bytes:
    """JSON of a message (orjson: a float as its shortest repr, a non-finite one as null;
    numpy values, sets and other objects through :func:`~fleetctl.sinks.state.json_value`,
    so a float32 is written as the double it is, as ``json.dumps`` did)."""
    return orjson.dumps(message, default=json_value, option=orjson.OPT_NON_STR_KEYS)


def _quote(text: str) -> bytes:
    """A JSON string literal, safe inside a bytes ``%`` template."""
    return orjson.dumps(text).replace(b"%", b"%%")


def _tokens(values: Any) -> list[bytes]:
    """The JSON of each item of a flat float array (or list of numbers and bools), in order:
    one orjson call for all of them; a non-finite number is ``null``."""
    data = orjson.dumps(values, option=orjson.OPT_SERIALIZE_NUMPY)
    return data[1:-1].split(b",") if len(data) > 2 else []


# ------------------------------------------------------------------ per-tick JSON


class StateEncoder:
    """The ``fleetctl.FleetState`` protobuf of a tick: a layout built once per run (ids,
    roles and field keys are constant), filled with the tick's numbers in one scatter."""

    _HEAD = 5  # t, reference x, y, vx, vy
    _WIDTH = 15  # doubles per robot: pose (3), front, target, nominal, repulsive, u (2 each), v, w

    def __init__(self, info: RunInfo):
        robots = [Layout().of("Robot", {"id": i, "role": r}) for i, r in zip(info.ids, info.roles)]
        self.encode = Layout().of("FleetState", parts={"robots": robots}).encoder()
        self.n = n = len(info.ids)
        self.doubles = np.zeros(self._HEAD + self._WIDTH * n)  # in the layout's order
        self.cells = self.doubles[self._HEAD:].reshape(n, self._WIDTH)
        self.flags = np.zeros((n, 3), dtype=bool)  # pose_valid, saturated, stopped

    def __call__(self, r: TickRecord) -> bytes:
        d, n, f = self.doubles, self.n, self.flags
        d[0], d[1:3], d[3:5] = r.t, r.ref_p[:2], r.ref_v[:2]
        np.concatenate((r.pose, r.front, r.target, r.nominal, r.repulsive, r.u, np.reshape(r.v, (n, 1)),
                        np.reshape(r.w, (n, 1))), axis=1, out=self.cells)
        f[:, 0], f[:, 1], f[:, 2] = r.pose_valid, r.saturated, r.stopped
        return self.encode(d=d, I=(r.tick,), b=f)


class PoseFrameEncoder:
    """The ``fleetctl.PoseFrame`` protobuf of a frame: a layout per set of body names and
    latency keys. Bodies given as arrays (``bodies.arrays()``, the simulated source's) are
    taken as they are; :class:`~fleetctl.types.BodyPose` objects are read field by field."""

    def __init__(self) -> None:
        self._keys: tuple | None = None
        self.encode: Any = None

    def __call__(self, tick: int, frame: Any) -> bytes:
        bodies, latency = frame.bodies, frame.latency
        keys = (tuple(bodies), tuple(latency))
        if keys != self._keys:
            self._keys = keys
            entries = [Layout().string(1, k).number(2, "d") for k in keys[1]]
            parts = [Layout().of("Body", {"name": k}) for k in keys[0]]
            self.encode = Layout().of("PoseFrame", parts={"latency": entries, "bodies": parts}).encoder()
        pose, valid = body_arrays(bodies)
        doubles = np.concatenate((np.fromiter(latency.values(), float, len(latency)), pose.ravel()))
        return self.encode(I=(tick,), q=(frame.capture_ns, frame.receive_ns, frame.frame_number), d=doubles, b=valid)


def body_arrays(bodies: Any) -> tuple[np.ndarray, np.ndarray]:
    """(n×3 poses, n validity flags) of a frame's bodies, in their order."""
    arrays = getattr(bodies, "arrays", None)
    if arrays is not None:
        _, pose, valid = arrays()
        return np.asarray(pose, dtype=float), np.asarray(valid, dtype=bool)
    values = list(bodies.values())
    pose = np.array([(b.x, b.y, b.theta) for b in values], dtype=float).reshape(len(values), 3)
    return pose, np.fromiter((b.valid for b in values), bool, len(values))


class TimingEncoder:
    """The ``fleetctl.LoopTiming`` protobuf of a tick (robots whose send failed appended)."""

    def __init__(self) -> None:
        self.encode = Layout().of("LoopTiming").encoder()

    def __call__(self, rec: TickRecord, dropped: int) -> bytes:
        data = self.encode(I=(rec.tick, dropped), q=(rec.t_ns, rec.now_ns), d=(rec.lateness_s, rec.compute_s))
        return data + b"".join(string_field(7, rid) for rid in rec.send_failed)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def pose_frame_message(tick: int, frame: Any) -> dict:
    """``fleetctl.PoseFrame`` of the frame a tick used (every body, as delivered), as a dict."""
    return {
        "tick": tick,
        "capture_ns": int(frame.capture_ns),
        "receive_ns": int(frame.receive_ns),
        "frame_number": int(frame.frame_number),
        "latency": {k: float(v) for k, v in frame.latency.items()},
        "bodies": [
            {"name": name, "x": _finite(b.x), "y": _finite(b.y), "theta": _finite(b.theta), "valid": bool(b.valid)}
            for name, b in frame.bodies.items()
        ],
    }


def status_message(rec: TickRecord) -> dict:
    """``fleetctl.Status`` of a tick: each link's RobotStatus and the pose source's counters."""
    links = []
    for rid, s in rec.link_status.items():
        odo, wheels = s.odometry, s.wheel_velocities
        links.append({
            "id": rid,
            "connected": bool(s.connected),
            "lost": bool(s.lost),
            "link_age_s": _finite(s.link_age_s),
            "odometry": None if odo is None else {"x": float(odo[0]), "y": float(odo[1]), "theta": float(odo[2])},
            "wheel_velocities": None if wheels is None else {"left": float(wheels[0]), "right": float(wheels[1])},
            "battery_v": None if s.battery_v is None else float(s.battery_v),
            "stalled": bool(s.stalled),
            "motors_enabled": bool(s.motors_enabled),
            "detail": str(s.detail),
        })
    return {"t": rec.t, "tick": rec.tick, "links": links, "source": dict(rec.source_status)}


class MetricsEncoder:
    """The ``fleetctl.Metrics`` JSON of a tick: per robot ‖front − target‖, nearest
    neighbour and ‖u‖, and the closest pair (a non-finite number is ``null``)."""

    def __init__(self, info: RunInfo):
        self.ids = info.ids
        n = len(info.ids)
        self.rows, self.cols = np.triu_indices(n, 1)
        robots = b",".join(b'{"id":' + _quote(i) + b',"error":%b,"nearest":%b,"speed":%b}' for i in info.ids)
        self.template = b'{"t":%b,"tick":%d,"min_distance":%b,"min_pair":%b,"robots":[' + robots + b"]}"
        self.buffer = np.zeros(2 + 3 * n)
        self.cells = self.buffer[2:].reshape(n, 3)

    def __call__(self, r: TickRecord) -> bytes:
        n = len(self.ids)
        d = None if r.distances is None else np.asarray(r.distances, dtype=float)
        if d is None or d.size != self.rows.size:  # not computed for this tick: here, off the loop
            diff = r.front[self.rows] - r.front[self.cols]
            d = np.hypot(diff[:, 0], diff[:, 1])
        square = np.full((n, n), math.inf)
        square[self.rows, self.cols] = d
        square[self.cols, self.rows] = d
        k = int(np.argmin(d)) if d.size else -1
        pair = _quote(f"{self.ids[self.rows[k]]}–{self.ids[self.cols[k]]}") if d.size else b'""'
        b, c = self.buffer, self.cells
        b[0], b[1] = r.t, d[k] if d.size else math.inf
        c[:, 0] = np.hypot(*(r.front - r.target).T)
        c[:, 1] = square.min(axis=1) if n > 1 else math.inf
        c[:, 2] = np.hypot(*np.asarray(r.u, dtype=float).T)
        toks = _tokens(b)
        return self.template % (toks[0], r.tick, toks[1], pair, *toks[2:])
