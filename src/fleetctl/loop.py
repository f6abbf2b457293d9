"""The fixed-rate control loop.

Each tick: newest poses → the law → (v, w) with limits → safety gate → links → sinks.
Deadlines advance by one period from the previous deadline on the loop's clock (never
``sleep(period)``), so compute time does not accumulate as drift; lateness and compute
time are measured every tick. Whatever ends the loop (duration, operator stop, an error),
every link is told to stop and is closed.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping, Sequence

import numpy as np
import structlog

from fleetctl._adapters import PoseSource, RobotLink
from fleetctl.clock import Clock
from fleetctl.config import Fleet
from fleetctl.errors import FleetError
from fleetctl.kinematics import front_point, unicycle_command
from fleetctl.law import ContainmentLaw, pairwise_distances
from fleetctl.records import Event, Sink, TickRecord
from fleetctl.safety import GateInput, SafetyGate

log = structlog.get_logger(__name__)

#: How long stop_all waits for each link to close, s.
CLOSE_TIMEOUT_S = 3.0


class ControlLoop:
    """Runs one fleet on one pose source and one link per robot, at ``fleet.rate_hz``."""

    def __init__(
        self,
        fleet: Fleet,
        source: PoseSource,
        links: Mapping[str, RobotLink],
        clock: Clock,
        sinks: Sequence[Sink] = (),
    ):
        self.fleet = fleet
        self.source = source
        self.links = links
        self.clock = clock
        self.sinks = list(sinks)
        self.law = ContainmentLaw(fleet)
        self.ids = self.law.graph.ids
        n = len(self.ids)
        robots = [fleet.robot(rid) for rid in self.ids]
        self.bodies = [r.body_key for r in robots]
        self.l = np.array([fleet.limit(r, "l") for r in robots])
        self.v_max = np.array([_or_inf(fleet.limit(r, "v_max")) for r in robots])
        self.w_max = np.array([_or_inf(fleet.limit(r, "w_max")) for r in robots])
        self.period_ns = round(1e9 / fleet.rate_hz)
        self.pose_timeout_s = fleet.safety.pose_timeout_s
        self._pose = np.zeros((n, 3))
        self._pose_ns = np.full(n, -(2**62), dtype=np.int64)
        self._seen = np.zeros(n, dtype=bool)
        self._tracked = np.zeros(n, dtype=bool)
        self._frame_ns = -(2**62)
        self._send_failed = np.zeros(n, dtype=bool)
        self.safety = SafetyGate(fleet, self.ids, self.v_max, self.w_max, self.l)
        self._stop_request: str | None = None
        self.t0_ns = clock.now_ns()
        self.ticks = 0

    # ------------------------------------------------------------------ control

    def request_stop(self, reason: str) -> None:
        """Ask the loop to stop at its next tick (safe from a signal handler)."""
        self._stop_request = reason
        interrupt = getattr(self.clock, "interrupt", None)
        if interrupt:
            interrupt()

    @property
    def stop_requested(self) -> str | None:
        """Why a stop was requested (an operator signal, a policy), or None."""
        return self._stop_request

    def run(self, duration_s: float | None) -> str:
        """Run until ``duration_s`` (None: until stopped); returns why it stopped."""
        last_tick = None if duration_s is None else round(duration_s * self.fleet.rate_hz)
        self.t0_ns = deadline = self.clock.now_ns()
        reason = "duration"
        try:
            while last_tick is None or self.ticks <= last_tick:
                if self._stop_request:
                    reason = self._stop_request
                    break
                self._tick(deadline)
                deadline += self.period_ns
                self.clock.sleep_until(deadline)
        except KeyboardInterrupt:
            reason = "interrupted"
        except BaseException as exc:
            reason = f"error: {type(exc).__name__}: {exc}"
            raise
        finally:
            self.stop_all(reason)
        return reason

    def stop_all(self, reason: str) -> None:
        """Command every robot to stop, then close every link; never raises.

        Each link gets its own thread (stop, then close), so a stuck link delays no other
        robot's stop; each is waited for at most CLOSE_TIMEOUT_S.
        """
        workers = [
            threading.Thread(target=_stop_and_close, args=(rid, link), name=f"stop-{rid}", daemon=True)
            for rid, link in self.links.items()
        ]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join(timeout=CLOSE_TIMEOUT_S)
        self.emit_event(Event(self._t(), "stop", reason))
        for sink in self.sinks:
            _call(sink, "on_stop", reason)

    # ------------------------------------------------------------------ one tick

    def step(self, deadline_ns: int) -> None:
        """Run one tick due at ``deadline_ns`` (clock ns), outside :meth:`run`'s pacing:
        for re-computing a recorded session tick by tick."""
        self._tick(deadline_ns)

    def _t(self) -> float:
        return (self.clock.now_ns() - self.t0_ns) * 1e-9

    def _tick(self, deadline_ns: int) -> None:
        start_ns = self.clock.now_ns()
        work_start = time.perf_counter_ns()  # compute time is real time, even on a sim clock
        t = (deadline_ns - self.t0_ns) * 1e-9
        frame = self.source.latest()
        valid, age = self._update_poses(frame, start_ns)
        x, y, th = self._pose.T
        z = front_point(x, y, th, self.l)
        out = self.law.compute(t, z, th, active=self._seen)
        v, w, u, saturated = unicycle_command(out.u, th, self.l, self.v_max, self.w_max)
        statuses = [link.status() for link in self.links.values()]
        distances = pairwise_distances(z)  # once a tick, for the gate and the sinks
        decision = self.safety.check(
            GateInput(t, np.where(self._seen[:, None], z, np.nan), th, v, w, valid, statuses,
                      self._send_failed, (start_ns - deadline_ns) * 1e-9, distances)
        )
        v, w, stopped = decision.v, decision.w, decision.stopped
        self.law.note_main_turn_rate(w[self.law.graph.main])
        self._send(v, w, decision.estop)
        for event in decision.events:
            self.emit_event(event)
        if decision.end_reason:
            self.request_stop(f"safety: {decision.end_reason}")
        compute_s = (time.perf_counter_ns() - work_start) * 1e-9
        record = TickRecord(
            tick=self.ticks,
            t=t,
            t_ns=deadline_ns,
            ref_p=out.reference.p,
            ref_v=out.reference.v,
            pose=self._pose.copy(),
            pose_valid=valid,
            pose_age_s=age,
            front=z,
            distances=distances,
            target=out.target,
            nominal=out.nominal,
            repulsive=out.repulsive,
            u=u,
            v=v,
            w=w,
            saturated=saturated & ~stopped,
            stopped=stopped,
            lateness_s=(start_ns - deadline_ns) * 1e-9,
            compute_s=compute_s,
            now_ns=start_ns,
            frame=frame,
            link_status=dict(zip(self.ids, statuses)),
            send_failed=tuple(rid for rid, failed in zip(self.ids, self._send_failed) if failed),
            source_status=dict(getattr(self.source, "status", dict)()),
        )
        for sink in self.sinks:
            _call(sink, "on_tick", record)
        self.ticks += 1

    def _update_poses(self, frame, now_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Take every body's newest pose. A robot is valid if its pose is fresh and tracked;
        a body the newest frame marks untracked is invalid at once, not after the timeout."""
        newer = frame.capture_ns > self._frame_ns
        if newer:
            self._frame_ns = frame.capture_ns
        for k, body in enumerate(self.bodies):
            pose = frame.bodies.get(body)
            if not newer or pose is None:
                continue
            self._tracked[k] = pose.valid
            if pose.valid:
                self._pose[k] = (pose.x, pose.y, pose.theta)
                self._pose_ns[k] = frame.capture_ns
                self._seen[k] = True
        age = (now_ns - self._pose_ns) * 1e-9
        return self._seen & self._tracked & (age <= self.pose_timeout_s), age

    def _send(self, v: np.ndarray, w: np.ndarray, estop: list[int]) -> None:
        """Send every command; a link that fails is reported to the gate next tick."""
        for k, rid in enumerate(self.ids):
            link = self.links[rid]
            try:
                if k in estop and hasattr(link, "estop"):
                    link.estop()
                link.send(v[k], w[k])
                self._send_failed[k] = False
            except FleetError as exc:
                if not self._send_failed[k]:
                    log.warning("send failed", robot=rid, error=str(exc))
                self._send_failed[k] = True

    def emit_event(self, event: Event) -> None:
        """Log an event and hand it to every sink."""
        log.info(event.kind, reason=event.reason, robots=list(event.robots), t=round(event.t, 3))
        for sink in self.sinks:
            _call(sink, "on_event", event)


def _or_inf(limit: float | None) -> float:
    return math.inf if limit is None else limit


def _stop_and_close(robot_id: str, link: RobotLink) -> None:
    for what, action in (("stop", link.stop), ("close", link.close)):
        try:
            action()
        except Exception as exc:  # a failing link must not keep the others moving
            log.warning(f"{what} failed", robot=robot_id, error=str(exc))


def _call(sink, method: str, *args) -> None:
    fn = getattr(sink, method, None)
    if fn is not None:
        fn(*args)
