"""The safety gate: each tick it decides which robots may move, and why the others may not.

Per robot: stale or untracked pose, stale neighbour broadcast (an agent), e-stop on the
hard distance, geofence, lost link, battery, stall, motors off. For the fleet: holds for
overruns, for a pose source that delivers nothing, and the configured policies. The gate
never changes a command: a robot moves with the law's limited (v, w) or is commanded to
stop (an e-stop for the distance rule). Every change of state is an
:class:`~fleetctl.records.Event` carrying its :class:`~fleetctl.reasons.Hold`.

The state is a boolean matrix (robot × reason), so a tick costs array operations, not a
loop over robots: the links' statuses arrive as arrays (:class:`LinkStatuses`) and close
pairs are found by the fleet's one neighbour search (``geometry.close_pairs``, the law's
too), not among all n² pairs of a large fleet.

A tick in which nothing changes costs little: a rule whose inputs are all healthy and that
holds no robot returns at once (the rule's "settled" state), and counts of a few booleans
use ``np.count_nonzero`` (a reduction such as ``.any()`` costs several times more on a
small fleet).

A link that reports error counters (``RobotStatus.counters``) raises a ``link_errors``
warning when they grow by more than :data:`LINK_ERRORS_MAX` within
:data:`LINK_ERRORS_WINDOW_S`, at most once per robot per window: an early sign of a bad
cable or radio, before the link is lost.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from fleetctl.config import Fleet
from fleetctl.control.geometry import ClosePairs, close_pairs, fence_test, pair_distances
from fleetctl.control.kinematics import front_velocity
from fleetctl.reasons import End, Ending, EventKind, Hold
from fleetctl.records import NO_HOLDS, Event, HoldState
from fleetctl.session.statuses import LinkStatuses, read_only
from fleetctl.types import RobotStatus

#: The reasons that stop one robot, in the order events are listed.
ROBOT_HOLDS = tuple(sorted((Hold.BATTERY, Hold.ESTOP, Hold.GEOFENCE, Hold.LINK_LOST, Hold.MOTORS_OFF,
                            Hold.STALE_NEIGHBOUR, Hold.STALE_POSE, Hold.STALL), key=lambda h: h.value))
_COL = {h: j for j, h in enumerate(ROBOT_HOLDS)}

#: The counters of ``RobotStatus.counters`` that count errors (ARIA's link_counters names).
ERROR_COUNTERS = ("bad_checksum", "resyncs", "timeouts", "rejected", "refused", "write_errors", "reconnects")
#: More errors than this within LINK_ERRORS_WINDOW_S raise a link_errors warning.
LINK_ERRORS_MAX = 5
LINK_ERRORS_WINDOW_S = 1.0
_ERROR_SLOTS = 10  # the window is tracked in slots of WINDOW / SLOTS


@dataclass
class GateInput:
    """One tick's facts: t (s), front points z (n×2, m; NaN for a robot never seen), headings
    θ (rad), the commanded (v, w), which poses are fresh, link statuses, links whose send
    failed, the tick's lateness (s), for an agent whether its neighbours' broadcasts
    are fresh, and what the law's search of z found: a distance every two robots are
    apart by (m; 0: none known) and its pairs (None: none), which spare the distance rule
    its own search when that radius is at least, or more than, the rule's."""

    t: float
    z: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    w: np.ndarray
    fresh: np.ndarray
    statuses: Sequence[RobotStatus] | LinkStatuses
    send_failed: np.ndarray
    lateness_s: float
    heard_fresh: np.ndarray | None = None
    apart: float = 0.0
    pairs: ClosePairs | None = None


@dataclass
class Decision:
    stopped: np.ndarray  # robots commanded to stop this tick
    estop: list[int] = field(default_factory=list)  # robots to e-stop now
    events: list[Event] = field(default_factory=list)
    ending: Ending | None = None  # a stop_all policy fired: the run must end
    holds: HoldState = NO_HOLDS  # who is held after this tick, and why


class SafetyGate:
    """Decides each tick which robots move. Robot order is the fleet's; l: front-point
    distances (m), for predicting where the commands take the front points."""

    def __init__(self, fleet: Fleet, ids: Sequence[str], l: np.ndarray):
        self.cfg = fleet.safety
        self.ids = tuple(ids)
        self.l = l
        n = len(ids)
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
        self._errors_at = np.full((n, _ERROR_SLOTS), -1, dtype=np.int64)  # error totals at slot starts
        self._errors_slot = -1
        self._errors_warned = np.full(n, -math.inf)  # t of each robot's last link_errors event
        self._holds = NO_HOLDS
        # rules whose last tick saw every input healthy and left no robot held: while their
        # inputs stay healthy, they would change nothing
        self._poses_settled = self._motors_settled = self._health_quiet = False
        self._settled_status: LinkStatuses | None = None  # statuses that left the link rules settled
        self._none_stopped = np.zeros(n, dtype=bool)  # the decision of a tick that holds no robot
        self._none_stopped.flags.writeable = False
        self._inside_fence = None if self.cfg.geofence is None else fence_test(self.cfg.geofence)
        self._battery_alarm_v = max((v for v in (self.cfg.battery_warn_v, self.cfg.battery_stop_v) if v is not None),
                                    default=-math.inf)  # below this, a battery rule may fire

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
        return set(self._reasons(self.ids.index(robot_id)))

    def hold_state(self) -> HoldState:
        """Who is held now, and why."""
        robot = {self.ids[k]: self._reasons(k) for k in np.flatnonzero(_any_row(self.active))}
        return HoldState(robot, frozenset(self.holds))

    def _reasons(self, k: int) -> frozenset[Hold]:
        return frozenset(h for h, on in zip(ROBOT_HOLDS, self.active[k]) if on)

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
        before, holds_before = self.active.tobytes(), set(self.holds)
        status = inp.statuses if isinstance(inp.statuses, LinkStatuses) else LinkStatuses.of(inp.statuses)
        self._poses(inp)
        self._neighbours(inp)
        if not self._links_unchanged(inp, status):
            quiet = self._links(inp, status)
            events += self._health(inp, status)
            self._settled_status = status if quiet and self._health_quiet and read_only(status) else None
        if status.counters is not None:
            events += self._link_errors(inp.t, status.counters)
        estop = self._distance(inp)
        self._fence(inp)
        self._overrun(inp)
        held = np.count_nonzero(self.active)
        ending = self._policies(inp, held)
        stopped = self._none_stopped if not held and not self.holds else _any_row(self.active) | bool(self.holds)
        if self.active.tobytes() != before or self.holds != holds_before:
            events += self._changes(inp.t, np.frombuffer(before, bool).reshape(self.active.shape), holds_before)
        if events:
            self._holds = self.hold_state()
        if ending:
            events.append(Event(inp.t, EventKind.STOP_ALL, ending.detail, level="error", cause=End.SAFETY))
        return Decision(stopped, estop, events, ending, self._holds)

    def _poses(self, inp: GateInput) -> None:
        """Stale or untracked → stopped at once; resumes after pose_resume_s of fresh poses."""
        since, fresh = self._fresh_since, inp.fresh
        every = np.count_nonzero(fresh) == len(fresh)
        if every and self._poses_settled:
            return
        since[~fresh] = math.nan
        since[fresh & np.isnan(since)] = inp.t
        col = _COL[Hold.STALE_POSE]
        self.active[:, col] = ~fresh | (self.active[:, col] & ~(inp.t - since >= self.cfg.pose_resume_s))
        self._poses_settled = every and not np.count_nonzero(self.active[:, col])

    def _neighbours(self, inp: GateInput) -> None:
        """An agent whose neighbours' broadcasts are stale holds its robot until they are fresh."""
        if inp.heard_fresh is not None:
            self.active[:, _COL[Hold.STALE_NEIGHBOUR]] = ~inp.heard_fresh

    def _links_unchanged(self, inp: GateInput, status: LinkStatuses) -> bool:
        """Whether the link rules (links, health, motors) would change nothing: the statuses
        are the very read-only arrays of a tick that left those rules settled (no link lost
        or recovering, no battery alarm, no stall, every motor on and none held for it),
        and no send failed since."""
        last = self._settled_status
        if last is None or np.count_nonzero(inp.send_failed):
            return False
        return all(getattr(last, name) is getattr(status, name) for name in LinkStatuses.ARRAYS)

    def _links(self, inp: GateInput, status: LinkStatuses) -> bool:
        """Lost links stop their robot; a recovered one resumes by the configured rule.
        Whether none is lost or recovering."""
        lost, since = status.lost | inp.send_failed | ~status.connected, self._healthy_since
        col = _COL[Hold.LINK_LOST]
        was = self.active[:, col]
        if not np.count_nonzero(lost) and not np.count_nonzero(was):
            return True  # none lost, none recovering
        since[lost] = math.nan
        self._confirmed[lost] = False
        recovering = ~lost & was
        since[recovering & np.isnan(since)] = inp.t
        if self.cfg.link_resume == "operator":
            ok = self._confirmed
        else:
            ok = inp.t - since >= self.cfg.link_resume_s
        self.active[:, col] = lost | (was & ~(recovering & ok))
        return False

    def _health(self, inp: GateInput, status: LinkStatuses) -> list[Event]:
        """Battery (warning once, stop latched), stall (latched), motors switched off."""
        warn, stop = self.cfg.battery_warn_v, self.cfg.battery_stop_v
        b = status.battery_v
        events = []
        if not np.count_nonzero(b < self._battery_alarm_v):  # no battery low (NaN: not reported)
            warn = stop = None
        if warn is not None and np.count_nonzero(low := b < warn):
            low &= ~self._battery_warned
            self._battery_warned |= low
            events = [Event(inp.t, EventKind.BATTERY_LOW, f"battery {b[k]:.2f} V < {warn:g} V", (self.ids[k],),
                            "warning", cause=Hold.BATTERY) for k in np.flatnonzero(low)]
        if stop is not None and np.count_nonzero(flat := b < stop):
            self.active[:, _COL[Hold.BATTERY]] |= flat  # a flat battery does not recover
        stall = self.cfg.stop_on_stall and np.count_nonzero(status.stalled)
        if stall:
            self.active[:, _COL[Hold.STALL]] |= status.stalled  # the flag clears once it stops pushing
        self._motors(inp.t, status)
        self._health_quiet = warn is None and stop is None and not stall and self._motors_settled
        return events

    def _motors(self, t: float, status: LinkStatuses) -> None:
        """Motors switched off on the robot → commanded zero, so it does not leap to an old
        setpoint when they come back; resumes after pose_resume_s with motors on. A lost
        link is the link rule's."""
        up = status.connected & ~status.lost
        on, since = up & status.motors, self._motors_since
        every = np.count_nonzero(on) == len(on)
        if every and self._motors_settled:
            return
        off = up & ~status.motors & self._motors_seen
        self._motors_seen |= on
        since[on & np.isnan(since)] = t
        since[off] = math.nan
        col = _COL[Hold.MOTORS_OFF]
        self.active[:, col] = (self.active[:, col] & ~(on & (t - since >= self.cfg.pose_resume_s))) | off
        self._motors_settled = every and not np.count_nonzero(self.active[:, col])

    def _link_errors(self, t: float, counters: Sequence[Mapping[str, int] | None]) -> list[Event]:
        """A warning when a link's error counters grew by more than LINK_ERRORS_MAX over the
        last window (measured from the start of the slot a window ago, so between 0.9 and
        1 window), rate-limited to one per robot per window. Counters are cumulative."""
        totals = np.fromiter((-1 if c is None else sum(int(c.get(k, 0)) for k in ERROR_COUNTERS)
                              for c in counters), np.int64, len(counters))
        slot_s = LINK_ERRORS_WINDOW_S / _ERROR_SLOTS
        slot = math.floor(t / slot_s)
        hist = self._errors_at
        new = (hist[:, 0] < 0) & (totals >= 0)
        hist[new] = totals[new, None]  # first report: its totals are the baseline
        if slot != self._errors_slot:
            # slots skipped by a gap in ticks hold the totals of the gap's start
            for j in range(max(self._errors_slot + 1, slot - _ERROR_SLOTS + 1), slot + 1):
                hist[:, j % _ERROR_SLOTS] = np.where(totals >= 0, totals, -1)
            self._errors_slot = slot
        oldest = hist[:, (slot + 1) % _ERROR_SLOTS]
        grown = np.where((totals >= 0) & (oldest >= 0), totals - np.minimum(oldest, totals), 0)
        fire = (grown > LINK_ERRORS_MAX) & (t - self._errors_warned >= LINK_ERRORS_WINDOW_S)
        events = []
        for k in np.flatnonzero(fire):
            self._errors_warned[k] = t
            counts = {key: int(counters[k].get(key, 0)) for key in ERROR_COUNTERS}
            events.append(Event(t, EventKind.LINK_ERRORS,
                                f"{int(grown[k])} link errors within {LINK_ERRORS_WINDOW_S:g} s",
                                (self.ids[k],), "warning", data={"errors": int(grown[k]), "counters": counts}))
        return events

    def _ahead(self, inp: GateInput, horizon_s: float) -> np.ndarray:
        """Where the commanded (v, w) take the front points in ``horizon_s``."""
        return inp.z + front_velocity(inp.v, inp.w, inp.theta, self.l) * horizon_s

    def _distance(self, inp: GateInput) -> list[int]:
        """E-stop (latched) a pair whose front-point distance is below the hard limit, or
        is below the law's d and would cross the hard limit within ``distance_lookahead_s``
        at the commanded velocities, so that the robots brake before the limit. (Above d
        the law itself keeps the pair apart; a straight-line prediction there would only
        cry wolf during the avoidance manoeuvres.)"""
        # both rules need the pair this close now; a robot never seen is in no pair
        radius = max(self.hard, self.d)
        if radius <= inp.apart:
            return []
        found = None if inp.pairs is None else inp.pairs.within(radius)
        if found is None:
            r, s = close_pairs(inp.z, radius, ~np.isnan(inp.z[:, 0]))
            now = pair_distances(inp.z, r, s)
        else:  # a pair at least ``radius`` apart now is held by neither rule
            r, s, now = found
        if len(r) == 0:
            return []
        later = pair_distances(self._ahead(inp, self.cfg.distance_lookahead_s), r, s)
        close = np.flatnonzero((now < self.hard) | ((now < self.d) & (later < self.hard)))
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
            self.active[:, _COL[Hold.GEOFENCE]] = ~self._inside_fence(self._ahead(inp, fence.lookahead_s))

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

    def _policies(self, inp: GateInput, any_held: int) -> Ending | None:
        """The configured policies; ``any_held``: how many (robot, reason) holds there are."""
        for hold, policy in ((Hold.STALE_POSE, self.cfg.on_stale_pose), (Hold.LINK_LOST, self.cfg.on_link_lost)):
            if policy == "continue":
                continue
            held = any_held and np.count_nonzero(self.held(hold))
            if policy == "hold_all":
                (self.holds.add if held else self.holds.discard)(hold)
            elif policy == "stop_all" and held:
                affected = ", ".join(self.ids[k] for k in np.flatnonzero(self.held(hold)))
                return Ending(End.SAFETY, f"{hold.value} ({affected}) with policy stop_all")
        # a pose source that delivers nothing has every robot stale: all are stopped already
        (self.holds.discard if np.count_nonzero(inp.fresh) else self.holds.add)(Hold.NO_POSES)
        if self.cfg.on_hard_distance == "all" and any_held and np.count_nonzero(self.held(Hold.ESTOP)):
            return Ending(End.SAFETY, "hard distance e-stop with policy all")
        return None

    def _changes(self, t: float, before: np.ndarray, holds_before: set[Hold]) -> list[Event]:
        out = []
        for k in np.flatnonzero(_any_row(before != self.active)):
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


def _any_row(a: np.ndarray) -> np.ndarray:
    """``a.any(axis=1)`` of a boolean matrix: one 64-bit word per row for a C-contiguous
    one of 8 columns (numpy's boolean reduction over short rows costs more than a rule)."""
    if a.shape[1] == 8 and a.flags.c_contiguous:
        return a.view(np.uint64)[:, 0] != 0
    return a.any(axis=1)
