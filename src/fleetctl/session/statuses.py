"""The links' statuses as the loop hands them on: as arrays to the safety gate
(:class:`LinkStatuses`), and as ``TickRecord.link_status`` (:class:`StatusView`) of a loop
with fleet-level link groups, the statuses built only when read, and pickled as their arrays
when they cross to a writer process."""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from fleetctl.types import RobotStatus




@dataclass(frozen=True)
class LinkStatuses:
    """The links' statuses as arrays over the fleet (what the gate reads of RobotStatus).

    counters: per robot its ``RobotStatus.counters`` (None where it keeps none), or None
    when no robot's link keeps any.
    """

    lost: np.ndarray  # as the link reports it
    connected: np.ndarray
    battery_v: np.ndarray  # NaN: not reported
    stalled: np.ndarray
    motors: np.ndarray
    counters: Sequence[Mapping[str, int] | None] | None = None

    #: The per-robot arrays.
    ARRAYS = ("lost", "connected", "battery_v", "stalled", "motors")

    @classmethod
    def of(cls, statuses: Sequence[RobotStatus]) -> LinkStatuses:
        n = len(statuses)
        lost = np.fromiter((s.lost for s in statuses), bool, n)
        connected = np.fromiter((s.connected for s in statuses), bool, n)
        battery = np.fromiter((math.nan if s.battery_v is None else s.battery_v for s in statuses), float, n)
        stalled = np.fromiter((s.stalled for s in statuses), bool, n)
        motors = np.fromiter((s.motors_enabled for s in statuses), bool, n)
        counters = [s.counters for s in statuses]
        return cls(lost, connected, battery, stalled, motors,
                   counters if any(c is not None for c in counters) else None)

    @classmethod
    def empty(cls, n: int) -> LinkStatuses:
        """n robots whose links have not reported: not connected (filled in by the caller)."""
        return cls(np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), np.full(n, math.nan),
                   np.zeros(n, dtype=bool), np.zeros(n, dtype=bool))


def read_only(status: LinkStatuses) -> bool:
    """Whether the statuses' arrays are all read-only: the same arrays are then the same values."""
    return not any(getattr(status, name).flags.writeable for name in LinkStatuses.ARRAYS)


class StatusView(Mapping):
    """``TickRecord.link_status``: robot id → RobotStatus, the fleet-level groups' built
    only when read (a sink that reads none costs nothing)."""

    __slots__ = ("_ids", "_index", "_objects", "_owner", "_arrays")

    def __init__(self, ids, index, objects, owner, arrays):
        self._ids, self._index, self._objects, self._owner, self._arrays = ids, index, objects, owner, arrays

    def __getitem__(self, rid: str) -> RobotStatus:
        k = self._index[rid]
        status = self._objects[k]
        if status is None:
            group, local = self._owner[k]
            status = self._objects[k] = group.links.status(self._arrays[group], local)
        return status

    def __iter__(self) -> Iterator[str]:
        return iter(self._ids)

    def __len__(self) -> int:
        return len(self._ids)

    def __reduce__(self):
        """Pickled as its arrays and each group's status function, not as objects: a writer
        in another process builds the statuses it reads (a group whose ``status`` is bound
        to its links, which cannot cross, is built here)."""
        built, groups = list(self._objects), {}
        for k, (group, local) in self._owner.items():
            make = group.links.status
            if built[k] is None and getattr(make, "__self__", None) is None:
                groups.setdefault(id(group), (make, self._arrays[group], []))[2].append((k, local))
            elif built[k] is None:
                built[k] = self[self._ids[k]]
        return _statuses_from, (self._ids, built, list(groups.values()))


def _statuses_from(ids, built, groups) -> dict[str, RobotStatus]:
    """The robot id → status mapping of a pickled :class:`StatusView`."""
    for make, arrays, rows in groups:
        for k, local in rows:
            built[k] = make(arrays, local)
    return dict(zip(ids, built))
