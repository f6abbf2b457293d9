"""A tick's numbers packed for a hand-over, and a run of such ticks as arrays.

The loop packs each tick into one buffer of doubles and one of flags (:func:`pack`). The
worker stacks a run of them into a :class:`TickBatch`: one row per tick, one column range
per field, so an encoder fills a channel's messages for the whole run in one numpy
scatter, and a :class:`TickRecord` is rebuilt only for the ticks that need one (the
decimated view, the statuses).

Doubles of a row: t, lateness_s, compute_s, ref_p (2), ref_v (2), pose (3n), front,
target, nominal, repulsive, u (2n each), v, w, pose_age_s (n each), the frame's body
poses (3m). Flags: pose_valid, saturated, stopped (n each), the bodies' valid (m).
"""

from __future__ import annotations

import pickle
from collections.abc import Sequence
from functools import cache
from typing import Any

import numpy as np

from fleetctl.records import TickRecord
from fleetctl.types import BodyArrays, PoseFrame

_SCALARS = ("t", "lateness_s", "compute_s")
_PLANAR = ("front", "target", "nominal", "repulsive", "u")
_ROBOT_FLAGS = ("pose_valid", "saturated", "stopped")


def body_arrays(bodies: Any) -> tuple[np.ndarray, np.ndarray]:
    """(n×3 poses, n validity flags) of a frame's bodies, in their order."""
    arrays = getattr(bodies, "arrays", None)
    if arrays is not None:
        _, pose, valid = arrays()
        return np.asarray(pose, dtype=float), np.asarray(valid, dtype=bool)
    values = list(bodies.values())
    pose = np.array([(b.x, b.y, b.theta) for b in values], dtype=float).reshape(len(values), 3)
    return pose, np.fromiter((b.valid for b in values), bool, len(values))


def fields(rec: TickRecord, status: bool, dropped: int) -> tuple:
    """A tick as its worker needs it (``status``: the link statuses are due and go along):
    (ints, doubles, flags, frame head, send_failed, statuses)."""
    frame = rec.frame
    names, body_pose, body_valid = (), np.zeros((0, 3)), np.zeros(0, dtype=bool)
    if frame is not None:
        names = tuple(frame.bodies)
        body_pose, body_valid = body_arrays(frame.bodies)
    doubles = np.concatenate(((rec.t, rec.lateness_s, rec.compute_s), rec.ref_p[:2], rec.ref_v[:2], rec.pose.ravel(),
                              *(getattr(rec, k).ravel() for k in _PLANAR), rec.v, rec.w, rec.pose_age_s,
                              np.ravel(body_pose)))
    flags = np.concatenate((rec.pose_valid, rec.saturated, rec.stopped, body_valid)).astype(np.uint8)
    head = None if frame is None else (frame.capture_ns, frame.receive_ns, frame.frame_number, dict(frame.latency),
                                       names)
    # a loop's status view pickles as its arrays: the statuses are built in the worker
    statuses = (rec.link_status, dict(rec.source_status)) if status else None
    return ((rec.tick, rec.t_ns, rec.now_ns, dropped), doubles.tobytes(), flags.tobytes(), head, rec.send_failed,
            statuses)


def pack(rec: TickRecord, status: bool, dropped: int) -> bytes:
    """:func:`fields`, pickled as a ``("tick", …)`` item of the hand-over."""
    return pickle.dumps(("tick", *fields(rec, status, dropped)), protocol=pickle.HIGHEST_PROTOCOL)


def shape_key(item: tuple) -> tuple:
    """What ticks of one batch share: their frame's bodies and latency keys (or no frame),
    of a tick's :func:`fields`."""
    head = item[3]
    return (None,) if head is None else (head[4], tuple(head[3]))


def frame_shape(frame: PoseFrame | None) -> tuple:
    """:func:`shape_key` of a tick that used ``frame``."""
    return (None,) if frame is None else (tuple(frame.bodies), tuple(frame.latency))


class TickBatch:
    """Consecutive ticks of an ``n``-robot fleet with the same :func:`shape_key`, as arrays.

    ``ints`` (k×4: tick, t_ns, now_ns, dropped), ``doubles`` and ``flags`` (k rows of the
    packed layout), ``heads``, ``send_failed``, ``statuses`` (one per tick); ``column(name)``
    a field over the run (k×…); ``record(i)`` the i-th tick's :class:`TickRecord`.
    """

    def __init__(self, n: int, items: Sequence[tuple], records: Sequence[TickRecord] | None = None):
        ints, doubles, flags, heads, send_failed, statuses = zip(*items, strict=True)
        k = len(items)
        self._set(n, np.array(ints, dtype=np.int64).reshape(k, 4),
                  np.frombuffer(b"".join(doubles), dtype=float).reshape(k, -1),
                  np.frombuffer(b"".join(flags), dtype=np.uint8).reshape(k, -1).view(bool),
                  heads, send_failed, statuses, records)

    def _set(self, n, ints, doubles, flags, heads, send_failed, statuses, records) -> None:
        self.n, self.k = n, len(ints)
        self.ints, self.doubles, self.flags = ints, doubles, flags
        self.heads, self.send_failed, self.statuses, self._records = heads, send_failed, statuses, records
        self.names: tuple[str, ...] = () if heads[0] is None else heads[0][4]
        self.at, self.flag_at = _offsets(n, len(self.names))

    def select(self, rows: Sequence[int]) -> TickBatch:
        """The batch of these ticks only (rows, in order; at least one)."""
        out = TickBatch.__new__(TickBatch)

        def pick(xs: Sequence) -> list:
            return [xs[i] for i in rows]

        out._set(self.n, self.ints[rows], self.doubles[rows], self.flags[rows], pick(self.heads),
                 pick(self.send_failed), pick(self.statuses), None if self._records is None else pick(self._records))
        return out

    @classmethod
    def of(cls, records: Sequence[TickRecord], dropped: int = 0) -> TickBatch:
        """The batch of ticks held as records (of one frame shape), in this process."""
        return cls(len(records[0].v), [fields(r, False, dropped) for r in records], records)

    def column(self, name: str) -> np.ndarray:
        """Field ``name`` for every tick: k×… (doubles, or flags for the flag fields)."""
        rows = self.flags if name in self.flag_at else self.doubles
        start, stop, shape = (self.flag_at if name in self.flag_at else self.at)[name]
        return rows[:, start:stop].reshape(self.k, *shape)

    def index(self, name: str) -> np.ndarray:
        """The positions of field ``name`` in a row (its doubles or flags), shaped as the field."""
        start, stop, shape = self.flag_at[name] if name in self.flag_at else self.at[name]
        return np.arange(start, stop).reshape(shape)

    def record(self, i: int) -> TickRecord:
        """The i-th tick's :class:`TickRecord`."""
        if self._records is not None:
            return self._records[i]
        d, b = self.doubles[i], self.flags[i]

        def take(name: str, row: np.ndarray = d, at: dict = self.at) -> np.ndarray:
            start, stop, shape = at[name]
            return row[start:stop].reshape(shape)

        def flag(name: str) -> np.ndarray:
            return take(name, b, self.flag_at)

        frame, head = None, self.heads[i]
        if head is not None:
            capture_ns, receive_ns, number, latency, names = head
            frame = PoseFrame(BodyArrays(names, take("bodies"), flag("bodies_valid")), capture_ns, receive_ns, number,
                              latency)
        tick, t_ns, now_ns, _ = (int(x) for x in self.ints[i])
        links, source = self.statuses[i] if self.statuses[i] is not None else ({}, {})
        return TickRecord(tick=tick, t=float(d[0]), t_ns=t_ns, ref_p=take("ref_p"), ref_v=take("ref_v"),
                          pose=take("pose"), pose_valid=flag("pose_valid"), pose_age_s=take("pose_age_s"),
                          distances=None, v=take("v"), w=take("w"), saturated=flag("saturated"),
                          stopped=flag("stopped"), lateness_s=float(d[1]), compute_s=float(d[2]), now_ns=now_ns,
                          frame=frame, link_status=links, send_failed=self.send_failed[i], source_status=source,
                          **{k: take(k) for k in _PLANAR})


@cache
def _offsets(n: int, m: int) -> tuple[dict, dict]:
    """(doubles, flags): field → (start, stop, shape) in a row of the packed layout."""
    doubles = [(k, ()) for k in _SCALARS] + [("ref_p", (2,)), ("ref_v", (2,)), ("pose", (n, 3))]
    doubles += [(k, (n, 2)) for k in _PLANAR] + [(k, (n,)) for k in ("v", "w", "pose_age_s")] + [("bodies", (m, 3))]
    flags = [(k, (n,)) for k in _ROBOT_FLAGS] + [("bodies_valid", (m,))]
    return _starts(doubles), _starts(flags)


def _starts(fields_: list[tuple[str, tuple]]) -> dict:
    out, at = {}, 0
    for name, shape in fields_:
        size = int(np.prod(shape))
        out[name] = (at, at + size, shape)
        at += size
    return out
