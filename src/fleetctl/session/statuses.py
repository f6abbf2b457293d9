"""``TickRecord.link_status`` of a loop with fleet-level link groups: the statuses built
only when read, and pickled as their arrays when they cross to a writer process."""

from __future__ import annotations

from collections.abc import Iterator, Mapping

from fleetctl.types import RobotStatus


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
