"""The safety gate: each tick it decides which robots may move, and why the others may not.

Per robot: stale or untracked pose, stale neighbour broadcast (an agent), e-stop on the
hard distance, geofence, lost link, battery, stall, motors off. For the fleet: holds for
overruns, for a pose source that delivers nothing, and the configured policies. The gate
never changes a command: a robot moves with the law's limited (v, w) or is commanded to
stop (an e-stop for the distance rule). Every change of state is an
:class:`~fleetctl.sinks.base.Event` carrying its :class:`~fleetctl.reasons.Hold`.

The state is a boolean matrix (robot × reason), so a tick costs array operations, not a
loop over robots.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fleetctl.config import Fleet
from fleetctl.control.geometry import inside_fence, pair_indices, pairwise_distances
from fleetctl.control.kinematics import front_velocity
from fleetctl.reasons import End, Ending, EventKind, Hold
from fleetctl.sinks.base import Event
from fleetctl.types import RobotStatus

#: The reasons that stop one robot, in the order events are listed.
ROBOT_HOLDS = tuple(sorted((Hold.BATTERY, Hold.ESTOP, Hold.GEOFENCE, Hold.LINK_LOST, Hold.MOTORS_OFF,
                            Hold.STALE_NEIGHBOUR, Hold.STALE_POSE, Hold.STALL), key=lambda h: h.value))
_COL = {h: j for j, h in enumerate(ROBOT_HOLDS)}


@dataclass
class GateInput:
    """One tick's facts: t (s), front points z (n×2, m; NaN for a robot never seen), headings
    θ (rad), the commanded (v, w), which poses are fresh, link statuses, links whose send
    failed, the tick's lateness (s), optionally the pairwise front-point distances, and for
    an agent whether its neighbours' broadcasts are fresh."""

    t: float
    z: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    w: np.ndarray
    fresh: np.ndarray
    statuses: Sequence[RobotStatus]
    send_failed: np.ndarray
    lateness_s: float
    distances: np.ndarray | None = None  # pairwise ‖z_r − z_s‖ (triu order), if the caller has them
    heard_fresh: np.ndarray | None = None


@dataclass
class Decision:
    stopped: np.ndarray  # robots commanded to stop this tick
    estop: list[int] = field(default_factory=list)  # robots to e-stop now
    events: list[Event] = field(default_factory=list)
    ending: Ending | None = None  # a stop_all policy fired: the run must end


@dataclass(frozen=True)
class _Statuses:
    """The links' statuses as arrays over the fleet."""

    lost: np.ndarray  # as the link reports it
    connected: np.ndarray
    battery_v: np.ndarray  # NaN: not reported
    stalled: np.ndarray
    motors: np.ndarray

    @classmethod
    def of(cls, statuses: Sequence[RobotStatus]) -> _Statuses:
        lost = np.fromiter((s.lost for s in statuses), bool, len(statuses))
        connected = np.fromiter((s.connected for s in statuses), bool, len(statuses))
        battery = np.fromiter((math.nan if s.battery_v is None else s.battery_v for s in statuses), float,
                              len(statuses))
        stalled = np.fromiter((s.stalled for s in statuses), bool, len(statuses))
        motors = np.fromiter((s.motors_enabled for s in statuses), bool, len(statuses))
        return cls(lost, connected, battery, stalled, motors)


class SafetyGate:
    """Decides each tick which robots move. Robot order is the fleet's; l: front-point
    distances (m), for predicting where the commands take the front points."""

    def __init__(self, fleet: Fleet, ids: Sequence[str], l: np.ndarray):
        self.cfg = fleet.safety
        self.ids = tuple(ids)
        self.l = l
        n = len(ids)
        self._pairs = pair_indices(n)
        self.d = fleet.avoidance.d
        self.hard = self.cfg.hard_distance_m or 0.75 * self.d
        self.active = np.zeros((n, len(ROBOT_HOLDS)), dtype=bool)  # why each robot is stopped
        self.holds: set[Hold] = set()  # why every robot is held
        self._fresh_since = np.full(n, math.nan)
        self._healthy_since = np.full(n, math.nan)
        self._confirmed = np.zeros(n, dtype=bool)
        self._battery_warned = np.zeros(n, dtype=bool)
        self._motors_seen = np.zeros(n, dtype=bool)
        self._motors_since = np.full(n, math.nan)
        self._pending_confirmations: list[int] = []
        self._overruns = 0
        self._on_time_since = math.nan

    def confirm_resume(self, robot_id: str) -> None:
        """The operator's confirmation that a reconnected robot may move again (from any
        thread; it is recorded as an event at the next tick)."""
        k = self.ids.index(robot_id)
        self._confirmed[k] = True
        self._pending_confirmations.append(k)

    @property
    def confirmed(self) -> tuple[str, ...]:
        """Robots the operator has confirmed since their link was last lost."""
        return tuple(rid for rid, ok in zip(self.ids, self._confirmed) if ok)

    def reasons(self, robot_id: str) -> set[Hold]:
        """Why a robot is stopped now (empty: it may move, unless the fleet is held)."""
        row = self.active[self.ids.index(robot_id)]
        return {h for h, on in zip(ROBOT_HOLDS, row) if on}

    def held(self, hold: Hold) -> np.ndarray:
        """Which robots ``hold`` stops now."""
        return self.active[:, _COL[hold]]

    # ------------------------------------------------------------------ the gate

    def check(self, inp: GateInput) -> Decision:
        events: list[Event] = []
        while self._pending_confirmations:
            k = self._pending_confirmations.pop(0)
            events.append(Event(inp.t, EventKind.OPERATOR_RESUME, "the operator confirmed the robot may resume",
                                (self.ids[k],)))
        before, holds_before = self.active.copy(), set(self.holds)
        status = _Statuses.of(inp.statuses)
        self._poses(inp)
        self._neighbours(inp)
        self._links(inp, status)
        events += self._health(inp, status)
        estop = self._distance(inp)
        self._fence(inp)
        self._overrun(inp)
        ending = self._policies(inp)
        stopped = self.active.any(axis=1) | bool(self.holds)
        events += self._changes(inp.t, before, holds_before)
        if ending:
            events.append(Event(inp.t, EventKind.STOP_ALL, ending.detail, level="error", cause=End.SAFETY))
        return Decision(stopped, estop, events, ending)

    def _poses(self, inp: GateInput) -> None:
        """Stale or untracked → stopped at once; resumes after pose_resume_s of fresh poses."""
        since, fresh = self._fresh_since, inp.fresh
        since[~fresh] = math.nan
        since[fresh & np.isnan(since)] = inp.t
        col = _COL[Hold.STALE_POSE]
        self.active[:, col] = ~fresh | (self.active[:, col] & ~(inp.t - since >= self.cfg.pose_resume_s))

    def _neighbours(self, inp: GateInput) -> None:
        """An agent whose neighbours' broadcasts are stale holds its robot until they are fresh."""
        if inp.heard_fresh is not None:
            self.active[:, _COL[Hold.STALE_NEIGHBOUR]] = ~inp.heard_fresh

    def _links(self, inp: GateInput, status: _Statuses) -> None:
        """Lost links stop their robot; a recovered one resumes by the configured rule."""
        lost, since = status.lost | inp.send_failed | ~status.connected, self._healthy_since
        since[lost] = math.nan
        self._confirmed[lost] = False
        col = _COL[Hold.LINK_LOST]
        was = self.active[:, col]
        recovering = ~lost & was
        since[recovering & np.isnan(since)] = inp.t
        if self.cfg.link_resume == "operator":
            ok = self._confirmed
        else:
            ok = inp.t - since >= self.cfg.link_resume_s
        self.active[:, col] = lost | (was & ~(recovering & ok))

    def _health(self, inp: GateInput, status: _Statuses) -> list[Event]:
        """Battery (warning once, stop latched), stall (latched), motors switched off."""
        warn, stop = self.cfg.battery_warn_v, self.cfg.battery_stop_v
        b = status.battery_v
        events = []
        if warn is not None:
            low = (b < warn) & ~self._battery_warned
            self._battery_warned |= low
            events = [Event(inp.t, EventKind.BATTERY_LOW, f"battery {b[k]:.2f} V < {warn:g} V", (self.ids[k],),
                            "warning", cause=Hold.BATTERY) for k in np.flatnonzero(low)]
        if stop is not None:
            self.active[:, _COL[Hold.BATTERY]] |= b < stop  # a flat battery does not recover
        if self.cfg.stop_on_stall:
            self.active[:, _COL[Hold.STALL]] |= status.stalled  # the flag clears once it stops pushing
        self._motors(inp.t, status)
        return events

    def _motors(self, t: float, status: _Statuses) -> None:
        """Motors switched off on the robot → commanded zero, so it does not leap to an old
        setpoint when they come back; resumes after pose_resume_s with motors on. A lost
        link is the link rule's."""
        up = status.connected & ~status.lost
        on, since = up & status.motors, self._motors_since
        off = up & ~status.motors & self._motors_seen
        self._motors_seen |= on
        since[on & np.isnan(since)] = t
        since[off] = math.nan
        col = _COL[Hold.MOTORS_OFF]
        self.active[:, col] = (self.active[:, col] & ~(on & (t - since >= self.cfg.pose_resume_s))) | off

    def _ahead(self, inp: GateInput, horizon_s: float) -> np.ndarray:
        """Where the commanded (v, w) take the front points in ``horizon_s``."""
        return inp.z + front_velocity(inp.v, inp.w, inp.theta, self.l) * horizon_s

    def _distance(self, inp: GateInput) -> list[int]:
        """E-stop (latched) a pair whose front-point distance is below the hard limit, or
        is below the law's d and would cross the hard limit within ``distance_lookahead_s``
        at the commanded velocities, so that the robots brake before the limit. (Above d
        the law itself keeps the pair apart; a straight-line prediction there would only
        cry wolf during the avoidance manoeuvres.)"""
        r, s = self._pairs
        seen = ~np.isnan(inp.z[:, 0])
        both = seen[r] & seen[s]
        if not both.any():
            return []
        now = pairwise_distances(inp.z) if inp.distances is None else inp.distances
        later = pairwise_distances(self._ahead(inp, self.cfg.distance_lookahead_s))
        close = np.flatnonzero(both & ((now < self.hard) | ((now < self.d) & (later < self.hard))))
        if len(close) == 0:
            return []
        hit = np.zeros(len(self.ids), dtype=bool)
        hit[r[close]] = hit[s[close]] = True
        if self.cfg.on_hard_distance == "all":
            hit[:] = True
        col = _COL[Hold.ESTOP]
        new = hit & ~self.active[:, col]
        self.active[:, col] |= hit
        return np.flatnonzero(new).tolist()

    def _fence(self, inp: GateInput) -> None:
        fence = self.cfg.geofence
        if fence is not None:
            self.active[:, _COL[Hold.GEOFENCE]] = ~inside_fence(self._ahead(inp, fence.lookahead_s), fence)

    def _overrun(self, inp: GateInput) -> None:
        """Repeated overruns hold every robot until the loop has kept time for overrun_release_s."""
        if inp.lateness_s > self.cfg.overrun_s:
            self._overruns, self._on_time_since = self._overruns + 1, math.nan
        else:
            self._overruns = 0
            if math.isnan(self._on_time_since):
                self._on_time_since = inp.t
        if self._overruns >= self.cfg.overrun_ticks:
            self.holds.add(Hold.OVERRUN)
        elif not math.isnan(self._on_time_since) and inp.t - self._on_time_since >= self.cfg.overrun_release_s:
            self.holds.discard(Hold.OVERRUN)

    def _policies(self, inp: GateInput) -> Ending | None:
        for hold, policy in ((Hold.STALE_POSE, self.cfg.on_stale_pose), (Hold.LINK_LOST, self.cfg.on_link_lost)):
            affected = [self.ids[k] for k in np.flatnonzero(self.held(hold))]
            if policy == "hold_all":
                (self.holds.add if affected else self.holds.discard)(hold)
            elif policy == "stop_all" and affected:
                return Ending(End.SAFETY, f"{hold.value} ({', '.join(affected)}) with policy stop_all")
        # a pose source that delivers nothing has every robot stale: all are stopped already
        (self.holds.add if not inp.fresh.any() else self.holds.discard)(Hold.NO_POSES)
        if self.cfg.on_hard_distance == "all" and self.held(Hold.ESTOP).any():
            return Ending(End.SAFETY, "hard distance e-stop with policy all")
        return None

    def _changes(self, t: float, before: np.ndarray, holds_before: set[Hold]) -> list[Event]:
        out = []
        for k in np.flatnonzero((before != self.active).any(axis=1)):
            rid = (self.ids[k],)
            for j in np.flatnonzero(self.active[k] & ~before[k]):
                h = ROBOT_HOLDS[j]
                out.append(Event(t, h, h.why, rid, h.level, cause=h))
            for j in np.flatnonzero(before[k] & ~self.active[k]):
                h = ROBOT_HOLDS[j]
                out.append(Event(t, EventKind.RESUME, f"{h.value} cleared", rid, cause=h))
        for h in sorted(self.holds - holds_before, key=lambda h: h.value):
            out.append(Event(t, EventKind.HOLD_ALL, f"every robot held: {h.value}", self.ids, "warning", cause=h))
        for h in sorted(holds_before - self.holds, key=lambda h: h.value):
            out.append(Event(t, EventKind.RELEASE, f"hold cleared: {h.value}", self.ids, cause=h))
        return out
