"""What the loop hands every sink: the run's identity, each tick, each event, the end.

A sink (recorder, verdict, telemetry, progress, live view) subclasses :class:`Sink` and
overrides what it observes; the loop calls ``on_start``, then ``on_tick`` and ``on_event``
as they come, then ``on_stop``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleetctl.reasons import End, Ending, EventKind, Hold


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

    @classmethod
    def of(cls, fleet: Any, fleet_text: str, kinds: tuple[str, str], dry_run: bool, start_ns: int) -> RunInfo:
        """The run of ``fleet`` (a validated fleet config) on the adapters named ``kinds``."""
        ids = tuple(r.id for r in fleet.robots)
        roles = tuple(r.role.value for r in fleet.robots)
        return cls(fleet, fleet_text, ids, roles, kinds[0], kinds[1], dry_run, start_ns, 1.0 / fleet.rate_hz)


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
    link_arrays: Any = None  # the statuses the gate read, as arrays over the fleet (session.gate.LinkStatuses)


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


class Sink:
    """Observes a run. Every method is a no-op: override what you need."""

    #: The file a sink writes, if it writes one (a recorder).
    path: Path | None = None
    #: Whether ``on_tick`` reads ``TickRecord.distances`` (every pair, O(N²)): a sink that
    #: does not says so, and the loop skips them when no sink does.
    needs_distances: bool = True

    def on_start(self, info: RunInfo) -> None:
        """Before the first tick (a sink that cannot start fails before a robot connects)."""

    def on_tick(self, record: TickRecord) -> None:
        """After every tick, on the loop's thread: keep it short."""

    def on_event(self, event: Event) -> None:
        """On every safety and lifecycle event."""

    def on_stop(self, ending: Ending) -> None:
        """After every robot was stopped and its link closed."""
