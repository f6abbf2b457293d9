"""The messages of the fleetctl channels, encoded: the per-tick ones in protobuf from fixed
layouts (:mod:`fleetctl.sinks.protobuf`), the rarer ones in JSON by orjson."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import orjson

from fleetctl.records import RunInfo
from fleetctl.sinks.packed import TickBatch
from fleetctl.sinks.protobuf import Layout, string_field


def _quote(text: str) -> bytes:
    """A JSON string literal, safe inside a bytes ``%`` template."""
    return orjson.dumps(text).replace(b"%", b"%%")


def _tokens(values: Any) -> list[bytes]:
    """The JSON of each item of a flat float array (or list of numbers and bools), in order:
    one orjson call for all of them; a non-finite number is ``null``."""
    data = orjson.dumps(values, option=orjson.OPT_SERIALIZE_NUMPY)
    return data[1:-1].split(b",") if len(data) > 2 else []


# ------------------------------------------------------------------ per-tick protobuf


def _messages(rows: np.ndarray) -> list[bytes]:
    return [row.tobytes() for row in rows]


class StateEncoder:
    """The ``fleetctl.FleetState`` protobuf of each tick of a :class:`TickBatch`: a layout
    built once per run (ids, roles and field keys are constant), filled for the whole batch
    in one scatter of the batch's own doubles."""

    _ROBOT = ("pose", "front", "target", "nominal", "repulsive", "u", "v", "w")  # the Robot message's doubles

    def __init__(self, info: RunInfo):
        robots = [Layout().of("Robot", {"id": i, "role": r}) for i, r in zip(info.ids, info.roles)]
        self.encode = Layout().of("FleetState", parts={"robots": robots}).encoder()
        self.n = len(info.ids)
        self._take: tuple | None = None

    def many(self, batch: TickBatch) -> list[bytes]:
        if self._take is None:  # where the layout's numbers are in a batch's rows
            at = batch.index
            cells = np.concatenate([at(k).reshape(self.n, -1) for k in self._ROBOT], axis=1)
            doubles = np.concatenate((at("t").reshape(1), at("ref_p"), at("ref_v"), cells.ravel()))
            flags = np.stack([at(k) for k in ("pose_valid", "saturated", "stopped")], axis=1).ravel()
            self._take = doubles, flags
        doubles, flags = self._take
        return _messages(self.encode.rows(batch.k, d=batch.doubles[:, doubles], I=batch.ints[:, :1],
                                          b=batch.flags[:, flags]))


class PoseFrameEncoder:
    """The ``fleetctl.PoseFrame`` protobuf of each tick's frame: a layout per set of body
    names and latency keys (the ticks of a batch share theirs)."""

    def __init__(self) -> None:
        self._keys: tuple | None = None
        self.encode: Any = None

    def many(self, batch: TickBatch) -> list[bytes]:
        """The frames of a batch whose ticks have one."""
        heads, k = batch.heads, batch.k
        keys = (batch.names, tuple(heads[0][3]))
        if keys != self._keys:
            self._keys = keys
            entries = [Layout().string(1, key).number(2, "d") for key in keys[1]]
            parts = [Layout().of("Body", {"name": name}) for name in keys[0]]
            self.encode = Layout().of("PoseFrame", parts={"latency": entries, "bodies": parts}).encoder()
        latency = np.array([list(h[3].values()) for h in heads], dtype=float).reshape(k, -1)
        doubles = np.concatenate((latency, batch.column("bodies").reshape(k, -1)), axis=1)
        return _messages(self.encode.rows(k, I=batch.ints[:, :1], q=[h[:3] for h in heads], d=doubles,
                                          b=batch.column("bodies_valid")))


class TimingEncoder:
    """The ``fleetctl.LoopTiming`` protobuf of each tick (robots whose send failed appended)."""

    def __init__(self) -> None:
        self.encode = Layout().of("LoopTiming").encoder()

    def many(self, batch: TickBatch) -> list[bytes]:
        ints = batch.ints
        out = _messages(self.encode.rows(batch.k, I=ints[:, [0, 3]], q=ints[:, 1:3], d=batch.doubles[:, 1:3]))
        for i, failed in enumerate(batch.send_failed):
            if failed:
                out[i] += b"".join(string_field(7, rid) for rid in failed)
        return out


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def status_message(t: float, tick: int, statuses: tuple) -> dict:
    """``fleetctl.Status`` of a tick from its packed statuses (:func:`~fleetctl.sinks.packed.pack`):
    each link's RobotStatus and the pose source's counters."""
    rows, source = statuses
    links = []
    for rid, (connected, lost, age, odo, wheels, battery, stalled, motors, detail) in rows:
        links.append({
            "id": rid,
            "connected": bool(connected),
            "lost": bool(lost),
            "link_age_s": _finite(age),
            "odometry": None if odo is None else {"x": float(odo[0]), "y": float(odo[1]), "theta": float(odo[2])},
            "wheel_velocities": None if wheels is None else {"left": float(wheels[0]), "right": float(wheels[1])},
            "battery_v": None if battery is None else float(battery),
            "stalled": bool(stalled),
            "motors_enabled": bool(motors),
            "detail": str(detail),
        })
    return {"t": t, "tick": tick, "links": links, "source": source}


class MetricsEncoder:
    """The ``fleetctl.Metrics`` JSON of each tick of a batch: per robot ‖front − target‖,
    nearest neighbour and ‖u‖, and the closest pair (a non-finite number is ``null``),
    computed for the whole batch at once."""

    def __init__(self, info: RunInfo):
        self.ids = info.ids
        n = len(info.ids)
        self.rows, self.cols = np.triu_indices(n, 1)
        self.pairs = [_quote(f"{self.ids[r]}–{self.ids[c]}") for r, c in zip(self.rows, self.cols)] or [b'""']
        robots = b",".join(b'{"id":' + _quote(i) + b',"error":%b,"nearest":%b,"speed":%b}' for i in info.ids)
        self.template = b'{"t":%b,"tick":%d,"min_distance":%b,"min_pair":%b,"robots":[' + robots + b"]}"

    def many(self, batch: TickBatch) -> list[bytes]:
        k, n = batch.k, len(self.ids)
        front, target, u = batch.column("front"), batch.column("target"), batch.column("u")
        diff = front[:, self.rows] - front[:, self.cols]
        d = np.hypot(diff[..., 0], diff[..., 1])  # k × pairs
        square = np.full((k, n, n), math.inf)
        square[:, self.rows, self.cols] = d
        square[:, self.cols, self.rows] = d
        closest = np.argmin(d, axis=1) if d.shape[1] else np.zeros(k, dtype=int)
        values = np.empty((k, 2 + 3 * n))  # t, min distance, then per robot: error, nearest, speed
        values[:, 0] = batch.column("t")
        values[:, 1] = d[np.arange(k), closest] if d.shape[1] else math.inf
        cells = values[:, 2:].reshape(k, n, 3)
        cells[..., 0] = np.hypot(*np.moveaxis(front - target, -1, 0))
        cells[..., 1] = square.min(axis=2) if n > 1 else math.inf
        cells[..., 2] = np.hypot(*np.moveaxis(u, -1, 0))
        out = []
        for row, tick, pair in zip(values, batch.ints[:, 0].tolist(), closest.tolist()):
            toks = _tokens(row)
            out.append(self.template % (toks[0], tick, toks[1], self.pairs[pair], *toks[2:]))
        return out
