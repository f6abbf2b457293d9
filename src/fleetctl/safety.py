"""The safety gate between the law and the links.

Every tick it decides, per robot, whether the law's (v, w) may be sent or the robot must
be stopped, and why: stale or untracked pose, e-stop on the hard distance, geofence, lost
link, battery, stall; and for the fleet, holds for overruns and the configured policies.
A stop is a command of zero velocity (an e-stop for the distance rule), never a silence.
Every change of state is an :class:`~fleetctl.records.Event` with its reason.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fleetctl._types import RobotStatus
from fleetctl.config import Fleet, Geofence
from fleetctl.law import pair_indices, pairwise_distances
from fleetctl.records import Event


@dataclass
class GateInput:
    """One tick's facts: t (s), front points z (n×2, m; NaN for a robot never seen), headings
    θ (rad), the law's (v, w), which poses are fresh, link statuses, links whose send failed,
    the tick's lateness (s) and, optionally, the pairwise front-point distances."""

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


@dataclass
class Decision:
    v: np.ndarray
    w: np.ndarray
    stopped: np.ndarray
    estop: list[int] = field(default_factory=list)  # robots to e-stop now
    events: list[Event] = field(default_factory=list)
    end_reason: str | None = None  # a stop_all policy fired: the run must end


def inside_fence(points: np.ndarray, fence: Geofence) -> np.ndarray:
    """Whether each point is inside the fence shrunk by its margin."""
    m = fence.margin
    if fence.polygon is None:
        lo, hi = np.array(fence.min) + m, np.array(fence.max) - m
        return np.all((points >= lo) & (points <= hi), axis=1)
    poly = np.array(fence.polygon)
    edges = np.roll(poly, -1, axis=0) - poly
    area2 = np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=-1) * (1 if area2 > 0 else -1)  # outward
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    depth = np.einsum("ek,pek->pe", normals, poly[None, :, :] - points[:, None, :])  # ≥ 0 inside
    return np.all(depth >= m, axis=1)


class SafetyGate:
    """Decides each tick which robots move. Robot order is the fleet's."""

    def __init__(self, fleet: Fleet, ids: Sequence[str], v_max: np.ndarray, w_max: np.ndarray, l: np.ndarray):
        self.cfg = fleet.safety
        self.ids = tuple(ids)
        self.v_max, self.w_max, self.l = v_max, w_max, l
        n = len(ids)
        self._pairs = pair_indices(n)
        self.d = fleet.avoidance.d
        self.hard = self.cfg.hard_distance_m or 0.75 * self.d
        self.reasons: list[set[str]] = [set() for _ in range(n)]  # why each robot is stopped
        self.holds: set[str] = set()  # why every robot is held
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

    # ------------------------------------------------------------------ the gate

    def check(self, inp: GateInput) -> Decision:
        events: list[Event] = []
        while self._pending_confirmations:
            k = self._pending_confirmations.pop(0)
            events.append(Event(inp.t, "operator_resume", "the operator confirmed the robot may resume", (self.ids[k],)))
        before = [set(r) for r in self.reasons]
        holds_before = set(self.holds)
        self._poses(inp)
        self._links(inp)
        self._health(inp, events)
        estop = self._distance(inp)
        self._fence(inp)
        self._overrun(inp)
        end = self._policies(inp)
        stopped = np.array([bool(r) for r in self.reasons]) | bool(self.holds)
        v = np.where(stopped, 0.0, np.clip(inp.v, -self.v_max, self.v_max))
        w = np.where(stopped, 0.0, np.clip(inp.w, -self.w_max, self.w_max))
        events += self._changes(inp.t, before, holds_before)
        if end:
            events.append(Event(inp.t, "stop_all", end, level="error"))
        return Decision(v, w, stopped, estop, events, end)

    def _set(self, k: int, reason: str, on: bool) -> None:
        (self.reasons[k].add if on else self.reasons[k].discard)(reason)

    def _poses(self, inp: GateInput) -> None:
        """Stale or untracked → stopped at once; resumes after pose_resume_s of fresh poses."""
        for k, fresh in enumerate(inp.fresh):
            if not fresh:
                self._fresh_since[k] = math.nan
                self._set(k, "stale_pose", True)
                continue
            if math.isnan(self._fresh_since[k]):
                self._fresh_since[k] = inp.t
            if inp.t - self._fresh_since[k] >= self.cfg.pose_resume_s:
                self._set(k, "stale_pose", False)

    def _links(self, inp: GateInput) -> None:
        """Lost links stop their robot; a recovered one resumes by the configured rule."""
        for k, status in enumerate(inp.statuses):
            lost = bool(inp.send_failed[k]) or status.lost or (not status.connected)
            if lost:
                self._healthy_since[k] = math.nan
                self._confirmed[k] = False
                self._set(k, "link_lost", True)
                continue
            if "link_lost" not in self.reasons[k]:
                continue
            if math.isnan(self._healthy_since[k]):
                self._healthy_since[k] = inp.t
            if self.cfg.link_resume == "operator":
                ok = self._confirmed[k]
            else:
                ok = inp.t - self._healthy_since[k] >= self.cfg.link_resume_s
            if ok:
                self._set(k, "link_lost", False)

    def _health(self, inp: GateInput, events: list[Event]) -> None:
        warn, stop = self.cfg.battery_warn_v, self.cfg.battery_stop_v
        for k, status in enumerate(inp.statuses):
            b = status.battery_v
            if b is not None and warn is not None and b < warn and not self._battery_warned[k]:
                self._battery_warned[k] = True
                events.append(Event(inp.t, "battery_low", f"battery {b:.2f} V < {warn:g} V", (self.ids[k],), "warning"))
            if b is not None and stop is not None and b < stop:
                self._set(k, "battery", True)  # latched: a flat battery does not recover
            if self.cfg.stop_on_stall and status.stalled:
                self._set(k, "stall", True)  # latched: the flag clears as soon as it stops pushing
            self._motors(k, status, inp.t)

    def _motors(self, k: int, status: RobotStatus, t: float) -> None:
        """Motors switched off on the robot → commanded zero, so it does not leap to an old
        setpoint when they come back; resumes after pose_resume_s with motors on."""
        if not status.connected or status.lost:
            return  # the link rule handles it
        if status.motors_enabled:
            self._motors_seen[k] = True
            if math.isnan(self._motors_since[k]):
                self._motors_since[k] = t
            if t - self._motors_since[k] >= self.cfg.pose_resume_s:
                self._set(k, "motors_off", False)
        elif self._motors_seen[k]:
            self._motors_since[k] = math.nan
            self._set(k, "motors_off", True)

    def _front_velocity(self, inp: GateInput) -> np.ndarray:
        """ż = A(θ)[v, w]ᵀ of the commands the law asks for (n×2, m/s)."""
        c, s = np.cos(inp.theta), np.sin(inp.theta)
        return np.stack([inp.v * c - self.l * inp.w * s, inp.v * s + self.l * inp.w * c], axis=-1)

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
        later = pairwise_distances(inp.z + self._front_velocity(inp) * self.cfg.distance_lookahead_s)
        close = np.flatnonzero(both & ((now < self.hard) | ((now < self.d) & (later < self.hard))))
        if len(close) == 0:
            return []
        hit = sorted({int(i) for c in close for i in (r[c], s[c])})
        if self.cfg.on_hard_distance == "all":
            hit = list(range(len(self.ids)))
        new = [k for k in hit if "estop" not in self.reasons[k]]
        for k in hit:
            self._set(k, "estop", True)
        return new

    def _fence(self, inp: GateInput) -> None:
        fence = self.cfg.geofence
        if fence is None:
            return
        ahead = inp.z + self._front_velocity(inp) * fence.lookahead_s
        ok = inside_fence(ahead, fence)
        for k in range(len(self.ids)):
            self._set(k, "geofence", not ok[k])

    def _overrun(self, inp: GateInput) -> None:
        """Repeated overruns hold every robot until the loop has kept time for overrun_release_s."""
        if inp.lateness_s > self.cfg.overrun_s:
            self._overruns, self._on_time_since = self._overruns + 1, math.nan
        else:
            self._overruns = 0
            if math.isnan(self._on_time_since):
                self._on_time_since = inp.t
        if self._overruns >= self.cfg.overrun_ticks:
            self.holds.add("overrun")
        elif not math.isnan(self._on_time_since) and inp.t - self._on_time_since >= self.cfg.overrun_release_s:
            self.holds.discard("overrun")

    def _policies(self, inp: GateInput) -> str | None:
        for reason, policy in (("stale_pose", self.cfg.on_stale_pose), ("link_lost", self.cfg.on_link_lost)):
            affected = [self.ids[k] for k, r in enumerate(self.reasons) if reason in r]
            if policy == "hold_all":
                (self.holds.add if affected else self.holds.discard)(reason)
            elif policy == "stop_all" and affected:
                return f"{reason} ({', '.join(affected)}) with policy stop_all"
        # a pose source that delivers nothing has every robot stale: all are stopped already
        (self.holds.add if not inp.fresh.any() else self.holds.discard)("no_poses")
        if self.cfg.on_hard_distance == "all" and any("estop" in r for r in self.reasons):
            return "hard distance e-stop with policy all"
        return None

    def _changes(self, t: float, before: list[set[str]], holds_before: set[str]) -> list[Event]:
        out = []
        for k, (old, new) in enumerate(zip(before, self.reasons)):
            for reason in sorted(new - old):
                level = "error" if reason in ("estop", "link_lost", "battery") else "warning"
                out.append(Event(t, reason, _WHY[reason], (self.ids[k],), level))
            for reason in sorted(old - new):
                out.append(Event(t, "resume", f"{reason} cleared", (self.ids[k],)))
        for reason in sorted(self.holds - holds_before):
            out.append(Event(t, "hold_all", f"every robot held: {reason}", self.ids, "warning"))
        for reason in sorted(holds_before - self.holds):
            out.append(Event(t, "release", f"hold cleared: {reason}", self.ids))
        return out


_WHY = {
    "stale_pose": "pose stale or not tracked",
    "link_lost": "robot link lost",
    "estop": "front-point distance below the hard limit",
    "geofence": "would leave the geofence",
    "battery": "battery below the stop threshold",
    "stall": "wheel stalled",
    "motors_off": "motors switched off on the robot",
}
