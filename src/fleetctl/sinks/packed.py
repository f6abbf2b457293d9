"""A tick packed by the loop for the writer process, and a run of packed ticks as arrays.

The loop packs each tick into one buffer of doubles and one of flags (:func:`pack`), and
when due its link statuses (:func:`pack_status`), with plain values only: no object of the
session or of an adapter crosses. The writer stacks a
run of them into a :class:`TickBatch`: one row per tick, one column range per field, so an
encoder fills a channel's messages for the whole run in one numpy scatter.

Doubles of a row: t, lateness_s, compute_s, ref_p (2), ref_v (2), pose (3n), front,
target, nominal, repulsive, u (2n each), v, w, pose_age_s (n each), the frame's body
poses (3m). Flags: pose_valid, saturated, stopped (n each), the bodies' valid (m).
"""

from __future__ import annotations

import pickle
import struct
from collections.abc import Mapping, Sequence
from functools import cache
from operator import attrgetter
from typing import Any

import numpy as np

from fleetctl.records import TickRecord
from fleetctl.sinks.schemas import JSON_MESSAGES

#: The length of each pickled item of a batch handed over.
LENGTH = struct.Struct("<I")
_PLANAR = ("front", "target", "nominal", "repulsive", "u")
#: The RobotStatus fields a ``/fleet/status`` link holds (after its id), in the order they are packed.
_LINK_VALUES = attrgetter(*(name for name, _, _ in JSON_MESSAGES["Link"][1:]))


def body_arrays(bodies: Any) -> tuple[np.ndarray, np.ndarray]:
    """(n×3 poses, n validity flags) of a frame's bodies, in their order."""
    arrays = getattr(bodies, "arrays", None)
    if arrays is not None:
        _, pose, valid = arrays()
        return np.asarray(pose, dtype=float), np.asarray(valid, dtype=bool)
    values = list(bodies.values())
    pose = np.array([(b.x, b.y, b.theta) for b in values], dtype=float).reshape(len(values), 3)
    return pose, np.fromiter((b.valid for b in values), bool, len(values))


def pack(rec: TickRecord, dropped: int) -> bytes:
    """A ``("tick", ints, doubles, flags, frame head, send_failed)`` item of the hand-over, pickled."""
    frame, head = rec.frame, None
    body_pose, body_valid = np.zeros((0, 3)), np.zeros(0, dtype=bool)
    if frame is not None:
        body_pose, body_valid = body_arrays(frame.bodies)
        head = (frame.capture_ns, frame.receive_ns, frame.frame_number, dict(frame.latency), tuple(frame.bodies))
    doubles = np.concatenate(((rec.t, rec.lateness_s, rec.compute_s), rec.ref_p[:2], rec.ref_v[:2], rec.pose.ravel(),
                              *(getattr(rec, k).ravel() for k in _PLANAR), rec.v, rec.w, rec.pose_age_s,
                              np.ravel(body_pose)))
    flags = np.concatenate((rec.pose_valid, rec.saturated, rec.stopped, body_valid)).astype(np.uint8)
    item = ("tick", (rec.tick, rec.t_ns, rec.now_ns, dropped), doubles.tobytes(), flags.tobytes(), head,
            rec.send_failed)
    return pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)


def pack_status(links: Mapping[str, Any], source: Mapping[str, Any]) -> bytes:
    """A ``("status", link rows, source counters)`` item: the statuses of the tick before it,
    each link's (id, RobotStatus values) as plain values. Built off the loop's thread (by
    the sender): a loop's status view builds its statuses only when read, and reading them
    costs more than packing the whole tick."""
    rows = tuple(zip(links, map(_LINK_VALUES, links.values())))
    return pickle.dumps(("status", rows, dict(source)), protocol=pickle.HIGHEST_PROTOCOL)


def shape_key(item: tuple) -> tuple:
    """What the ticks of one batch share: their frame's bodies and latency keys (or no
    frame), of an unpickled tick item without its kind."""
    head = item[3]
    return (None,) if head is None else (head[4], tuple(head[3]))


class Decimation:
    """Which ticks a channel of ``rate_hz`` takes, by their clock time (ticks may come at a
    varying rate): one at least ``1/rate_hz`` after the last taken, less half the loop's
    nominal period, so that at a fixed rate it takes every round(loop rate / rate_hz)-th
    tick, as counting ticks would. In integer ns: no float rounding drifts. 0 Hz: none."""

    def __init__(self, rate_hz: float, period_s: float):
        self.interval_ns = round(1e9 / rate_hz - 0.5e9 * period_s) if rate_hz > 0 else None
        self.last_ns: int | None = None

    def take(self, t_ns: int) -> bool:
        """Whether the tick at ``t_ns`` is taken (then the next is counted from it)."""
        if self.interval_ns is None or (self.last_ns is not None and t_ns - self.last_ns < self.interval_ns):
            return False
        self.last_ns = t_ns
        return True


class TickBatch:
    """Consecutive ticks of an ``n``-robot fleet with the same :func:`shape_key`, as arrays.

    ``ints`` (k×4: tick, t_ns, now_ns, dropped), ``doubles`` and ``flags`` (k rows of the
    packed layout), ``heads``, ``send_failed``, ``statuses`` (one per tick: the unpickled
    :func:`pack_status` without its kind, or None); ``column(name)`` a field over the run (k×…).
    """

    def __init__(self, n: int, items: Sequence[tuple]):
        ints, doubles, flags, self.heads, self.send_failed, self.statuses = zip(*items, strict=True)
        self.n, self.k = n, len(items)
        self.ints = np.array(ints, dtype=np.int64).reshape(self.k, 4)
        self.doubles = np.frombuffer(b"".join(doubles), dtype=float).reshape(self.k, -1)
        self.flags = np.frombuffer(b"".join(flags), dtype=np.uint8).reshape(self.k, -1).view(bool)
        self.names: tuple[str, ...] = () if self.heads[0] is None else self.heads[0][4]
        self.at = _offsets(n, len(self.names))

    def select(self, rows: Sequence[int]) -> TickBatch:
        """The batch of these ticks only (rows, in order; at least one)."""
        out = object.__new__(TickBatch)
        out.__dict__.update(self.__dict__, k=len(rows), ints=self.ints[rows], doubles=self.doubles[rows],
                            flags=self.flags[rows], heads=[self.heads[i] for i in rows],
                            send_failed=[self.send_failed[i] for i in rows],
                            statuses=[self.statuses[i] for i in rows])
        return out

    def column(self, name: str) -> np.ndarray:
        """Field ``name`` for every tick: k×… (doubles, or flags for the flag fields)."""
        is_flag, start, stop, shape = self.at[name]
        return (self.flags if is_flag else self.doubles)[:, start:stop].reshape(self.k, *shape)


def row_width(n: int) -> int:
    """The doubles of a row before the frame's bodies (the tick's own fields)."""
    return _offsets(n, 0)["bodies"][1]


def unpack_row(n: int, doubles: np.ndarray, flags: np.ndarray) -> dict[str, Any]:
    """The tick's own fields of one row (its doubles and flags before the bodies'), by name."""
    out = {}
    for name, (is_flag, start, stop, shape) in _offsets(n, 0).items():
        if not name.startswith("bodies"):
            value = (flags if is_flag else doubles)[start:stop].reshape(shape)
            out[name] = value[()] if shape == () else value
    return out


@cache
def _offsets(n: int, m: int) -> dict[str, tuple[bool, int, int, tuple]]:
    """field → (a flag?, start, stop, shape) in a row of the packed layout."""
    doubles = [("t", ()), ("lateness_s", ()), ("compute_s", ()), ("ref_p", (2,)), ("ref_v", (2,)), ("pose", (n, 3))]
    doubles += [(k, (n, 2)) for k in _PLANAR] + [(k, (n,)) for k in ("v", "w", "pose_age_s")] + [("bodies", (m, 3))]
    flags = [(k, (n,)) for k in ("pose_valid", "saturated", "stopped")] + [("bodies_valid", (m,))]
    out = {}
    for is_flag, fields in ((False, doubles), (True, flags)):
        at = 0
        for name, shape in fields:
            size = int(np.prod(shape))
            out[name] = (is_flag, at, at + size, shape)
            at += size
    return out
