"""The messages of the fleetctl channels, encoded: the per-tick ones in protobuf from
templates (:mod:`fleetctl.sinks.protobuf`), the rarer ones in JSON by orjson."""

from __future__ import annotations

import math
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np
import orjson

from fleetctl.records import RunInfo
from fleetctl.sinks.packed import TickBatch, row_width, unpack_row
from fleetctl.sinks.protobuf import Template, message_class
from fleetctl.sinks.schemas import fleet_state


def _quote(text: str) -> bytes:
    """A JSON string literal, safe inside a bytes ``%`` template."""
    return orjson.dumps(text).replace(b"%", b"%%")


def _tokens(values: Any) -> list[bytes]:
    """The JSON of each item of a flat float array (or list of numbers and bools), in order:
    one orjson call for all of them; a non-finite number is ``null``."""
    data = orjson.dumps(values, option=orjson.OPT_SERIALIZE_NUMPY)
    return data[1:-1].split(b",") if len(data) > 2 else []


# ------------------------------------------------------------------ per-tick protobuf


def _serialize(name: str, message: Callable[..., dict]) -> Callable[..., bytes]:
    """A :class:`Template`'s builder: the protobuf runtime's message ``name`` of the dict
    ``message(d, q, I, b)`` returns."""
    cls = message_class(name)
    return lambda d, q, I, b, _: cls(**message(d, q, I, b)).SerializeToString()  # noqa: E741


class StateEncoder:
    """The ``fleetctl.FleetState`` protobuf of each tick of a :class:`TickBatch`: the
    message :func:`~fleetctl.sinks.schemas.fleet_state` gives (what telemetry publishes),
    as a template of the packed row built once per run."""

    def __init__(self, info: RunInfo):
        n, self.info = len(info.ids), info
        counts = {"d": row_width(n), "I": 1, "b": 3 * n}  # the row's own fields, then the frame's bodies
        self.template = Template(_serialize("fleetctl.FleetState", self._message), counts)

    def _message(self, d, q, I, b) -> dict:  # noqa: E741
        fields = unpack_row(len(self.info.ids), d, b)
        return fleet_state(SimpleNamespace(tick=int(I[0]), **fields), self.info)

    def many(self, batch: TickBatch) -> list[bytes]:
        # the whole rows: a template takes only its own columns (the bodies' are past them)
        return self.template.rows(batch.k, d=batch.doubles, I=batch.ints[:, :1], b=batch.flags)


class PoseFrameEncoder:
    """The ``fleetctl.PoseFrame`` protobuf of each tick's frame: a template per set of body
    names and latency keys (the ticks of a batch share theirs)."""

    def __init__(self) -> None:
        self._keys: tuple | None = None
        self.template: Any = None

    def many(self, batch: TickBatch) -> list[bytes]:
        """The frames of a batch whose ticks have one."""
        heads, k = batch.heads, batch.k
        keys = (batch.names, tuple(heads[0][3]))
        if keys != self._keys:
            self._keys, (names, latency) = keys, keys

            def message(d, q, I, b) -> dict:  # noqa: E741
                bodies = [{"name": name, "x": x, "y": y, "theta": theta, "valid": valid}
                          for name, (x, y, theta), valid in zip(names, d[len(latency):].reshape(-1, 3), b)]
                return {"tick": I[0], "capture_ns": q[0], "receive_ns": q[1], "frame_number": q[2],
                        "latency": dict(zip(latency, d)), "bodies": bodies}

            self.template = Template(_serialize("fleetctl.PoseFrame", message),
                                     {"d": len(latency) + 3 * len(names), "q": 3, "I": 1, "b": len(names)})
        latency = np.array([list(h[3].values()) for h in heads], dtype=float).reshape(k, -1)
        doubles = np.concatenate((latency, batch.column("bodies").reshape(k, -1)), axis=1)
        return self.template.rows(k, d=doubles, q=[h[:3] for h in heads], I=batch.ints[:, :1],
                                  b=batch.column("bodies_valid"))


class TimingEncoder:
    """The ``fleetctl.LoopTiming`` protobuf of each tick (robots whose send failed appended:
    a repeated field may come in pieces)."""

    def __init__(self) -> None:
        self.cls = message_class("fleetctl.LoopTiming")
        self.template = Template(_serialize("fleetctl.LoopTiming", lambda d, q, I, b: {  # noqa: E741
            "tick": I[0], "t_ns": q[0], "now_ns": q[1], "lateness_s": d[0], "compute_s": d[1], "dropped": I[1]}),
            {"d": 2, "q": 2, "I": 2})

    def many(self, batch: TickBatch) -> list[bytes]:
        ints = batch.ints
        out = self.template.rows(batch.k, d=batch.doubles[:, 1:3], q=ints[:, 1:3], I=ints[:, [0, 3]])
        for i, failed in enumerate(batch.send_failed):
            if failed:
                out[i] += self.cls(send_failed=failed).SerializeToString()
        return out


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def status_message(t: float, tick: int, statuses: tuple) -> dict:
    """``fleetctl.Status`` of a tick from its packed statuses (:func:`~fleetctl.sinks.packed.pack_status`):
    each link's RobotStatus and the pose source's counters."""
    rows, source = statuses
    links = [{"id": rid, "connected": bool(connected), "lost": bool(lost),
              "link_age_s": float(age) if math.isfinite(age) else None,
              "odometry": None if odo is None else {"x": float(odo[0]), "y": float(odo[1]), "theta": float(odo[2])},
              "wheel_velocities": None if wheels is None else {"left": float(wheels[0]), "right": float(wheels[1])},
              "battery_v": None if battery is None else float(battery), "stalled": bool(stalled),
              "motors_enabled": bool(motors), "detail": str(detail)}
             for rid, (connected, lost, age, odo, wheels, battery, stalled, motors, detail) in rows]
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
