"""What a run hands its observers: the run's identity, each tick, who is held, each event.

Base-layer data: the session makes them, the sinks, the audit and the agents read them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fleetctl.reasons import End, EventKind, Hold


@dataclass(frozen=True, slots=True)
class RunInfo:
    """What a run is: its fleet, the adapters in use, the start time (clock ns) and
    whether its clock is the host's monotonic clock (``realtime``) or a simulated one."""

    fleet: Any
    fleet_text: str
    ids: tuple[str, ...]
    roles: tuple[str, ...]
    pose_source: str
    robot_link: str
    dry_run: bool
    start_ns: int
    period_s: float
    realtime: bool

    @classmethod
    def of(cls, fleet: Any, fleet_text: str, kinds: tuple[str, str], dry_run: bool, start_ns: int,
           realtime: bool = False) -> RunInfo:
        """The run of ``fleet`` (a validated fleet config) on the adapters named ``kinds``."""
        ids = tuple(r.id for r in fleet.robots)
        roles = tuple(r.role.value for r in fleet.robots)
        return cls(fleet, fleet_text, ids, roles, kinds[0], kinds[1], dry_run, start_ns, 1.0 / fleet.rate_hz,
                   realtime)


@dataclass(frozen=True, slots=True)
class HoldState:
    """Who the safety gate holds after a tick, and why: each robot's own holds (stale pose,
    lost link, e-stop...) and the fleet's (``hold_all``, overrun). The gate makes a new one
    only when a hold changes, so a tick costs nothing for it."""

    robot: Mapping[str, frozenset[Hold]] = field(default_factory=dict)  # only robots with a hold of their own
    fleet: frozenset[Hold] = frozenset()

    def waiting_for_operator(self) -> list[str]:
        """Robots held for a lost link: with ``link_resume: operator`` they wait for the
        operator's confirmation once the link answers again."""
        return [rid for rid, hs in self.robot.items() if Hold.LINK_LOST in hs]

    def summary(self) -> str:
        """``2 held: R2 stale_pose, R3 link_lost; all held: overrun`` (empty: none)."""
        parts = []
        if self.robot:
            parts.append(f"{len(self.robot)} held: " + ", ".join(
                f"{rid} {'+'.join(sorted(h.value for h in hs))}" for rid, hs in self.robot.items()))
        if self.fleet:
            parts.append("all held: " + "+".join(sorted(h.value for h in self.fleet)))
        return "; ".join(parts)


NO_HOLDS = HoldState()


class OnDemand(Mapping):
    """A mapping read from ``read()`` when first looked at, then kept. The loop hands the
    pose source's status to its sinks this way: building it costs tens of µs (NatNet's
    counters) and the recorder writes it only at its status rate. Read it within
    ``on_tick``, on the loop's thread, for it to be that tick's."""

    __slots__ = ("_read", "_value")

    def __init__(self, read):
        self._read, self._value = read, None

    def _mapping(self) -> dict:
        if self._value is None:
            self._value = dict(self._read())
        return self._value

    def __getitem__(self, key):
        return self._mapping()[key]

    def __iter__(self):
        return iter(self._mapping())

    def __len__(self) -> int:
        return len(self._mapping())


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
    source_status: Mapping = field(default_factory=dict)  # the pose source's counters (see OnDemand)
    link_arrays: Any = None  # the statuses the gate read, as arrays over the fleet (session.statuses.LinkStatuses)
    holds: HoldState = NO_HOLDS  # who the gate holds after this tick, and why


@dataclass(frozen=True, slots=True)
class Event:
    """A safety or lifecycle event.

    kind: an :class:`EventKind`, or the :class:`Hold` that stopped ``robots``.
    reason: what an operator reads. cause: the typed reason behind a resume, a fleet
    hold or release (a Hold), or the end of the run (an End).
    """

    t: float
    kind: EventKind | Hold
    reason: str
    robots: tuple[str, ...] = ()
    level: str = "info"
    cause: Hold | End | None = None
    data: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The ``fleetctl.Event`` message (and the Zenoh event payload)."""
        cause = None if self.cause is None else self.cause.value
        return {"t": self.t, "kind": self.kind.value, "reason": self.reason, "robots": list(self.robots),
                "level": self.level, "cause": cause}
