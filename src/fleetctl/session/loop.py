"""The control loop, at a fixed rate or paced by the pose frames: one tick, one pipeline.

    poses (PoseSource.latest) → the tick (``session/tick.py``: law, (v, w) within limits,
    safety gate; every row) → links (RobotLink.send) → sinks

Deadlines advance by one period from the previous deadline on the loop's clock (never
``sleep(period)``), so compute time does not accumulate as drift; lateness and compute
time are measured every tick. With ``pacing: frames`` a tick is due when a new frame
arrives (the source's ``wait_frame``, no polling), within ``max_rate_hz`` and the pose
timeout; its t and lateness are measured from that arrival. Whatever ends the loop
(duration, operator stop, an error), every link is told to stop and is closed.

A tick's cost is arrays over the fleet, not a loop over robots, wherever the adapters
allow it (both are duck-typed, so an adapter needs nothing from this module):

- a frame whose ``bodies`` has ``arrays() -> (names, pose k×3, valid k)`` is copied into
  the fleet's arrays at once (else body by body, as a NatNet frame is);
- links that declare :data:`FLEET_LINKS` and return a fleet-level object from
  ``fleet_links()`` (whose ``member(robot_id)`` is that very link) are commanded with one ``send(rows, v, w) -> failed`` and read with one
  ``statuses() -> arrays`` per group (``status(arrays, k)`` builds one RobotStatus on
  demand, for a sink that reads ``TickRecord.link_status``); other links, one call each;
- the all-pairs distances of ``TickRecord.distances`` (n²/2 of them) are computed only
  when a sink needs them (``Sink.needs_distances``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping, Sequence

import numpy as np
import structlog

from fleetctl.config import Fleet
from fleetctl.control.geometry import pairwise_distances
from fleetctl.control.kinematics import front_point
from fleetctl.control.law import Broadcast
from fleetctl.errors import FleetError
from fleetctl.reasons import End, Ending, EventKind
from fleetctl.clock import Clock
from fleetctl.interfaces import ESTOP, FramePaced, PoseSource, RobotLink, frame_paced
from fleetctl.session.commands import CommandPort
from fleetctl.session.gate import SafetyGate
from fleetctl.session.poses import FleetPoses
from fleetctl.session.statuses import LinkStatuses, StatusView
from fleetctl.session.tick import LimitArrays, TickInput, TickOutput, run_tick
from fleetctl.records import Event, OnDemand, TickRecord
from fleetctl.sinks.base import Sink
from fleetctl.types import PoseFrame, RobotStatus

__all__ = ["CLOSE_TIMEOUT_S", "FLEET_LINKS", "ControlLoop", "pacing_source"]

log = structlog.get_logger(__name__)

#: How long stop_all waits for each link to close, s.
CLOSE_TIMEOUT_S = 3.0

#: The capability of a link that belongs to a fleet-level link object (``fleet_links()``).
FLEET_LINKS = "fleet_links"


class _LinkGroup:
    """Robots whose links share one fleet-level link object: rows (the loop's order) and
    their indices in the object's ``ids``."""

    def __init__(self, fleet_links, rows: list[int], local: list[int], n: int):
        self.links = fleet_links
        self.rows = np.array(rows, dtype=np.intp)
        self.local = np.array(local, dtype=np.intp)
        self.local.flags.writeable = False  # the same each tick: the links may check it once
        self.whole = rows == local == list(range(n))  # every robot, in the loop's order


class ControlLoop:
    """Runs one fleet on one pose source and one link per robot, at ``fleet.rate_hz`` or
    paced by the frames (``fleet.pacing``)."""

    def __init__(self, fleet: Fleet, source: PoseSource, links: Mapping[str, RobotLink], clock: Clock,
                 sinks: Sequence[Sink] = (), log_events: bool = True):
        self.fleet = fleet
        self.log_events = log_events
        self.source = source
        self.links = links
        self.clock = clock
        self.sinks = list(sinks)
        self.law = fleet.build_law()
        self.ids = self.law.ids
        self.limits = LimitArrays.of(fleet, self.ids)
        self.period_ns = round(1e9 / fleet.rate_hz)
        # pacing: frames: the shortest time between ticks, and the longest (the pose timeout)
        self.min_period_ns = round(1e9 / fleet.max_rate_hz)
        self.floor_ns = round(fleet.safety.pose_timeout_s * 1e9)
        self._paced: FramePaced | None = None  # the source pacing the ticks, while it does
        self.poses = FleetPoses([fleet.robot(rid).body_key for rid in self.ids], fleet.safety.pose_timeout_s)
        self.broadcast = Broadcast.silent(len(self.ids))  # what every robot published last tick
        self.safety = SafetyGate(fleet, self.ids, self.limits.l)
        self._send_failed = np.zeros(len(self.ids), dtype=bool)
        self._index = {rid: k for k, rid in enumerate(self.ids)}
        self._groups: list[_LinkGroup] | None = None  # resolved at the first tick (links connect first)
        self._single: list[int] = []
        self._owner: dict[int, tuple[_LinkGroup, int]] = {}
        self._stop_request: Ending | None = None
        #: the operator's commands (console, Zenoh, signals) come through this port alone
        self.commands = CommandPort(self.ids, self.request_stop)
        self.t0_ns = clock.now_ns()
        self.ticks = 0

    # ------------------------------------------------------------------ control

    def request_stop(self, ending: Ending) -> None:
        """Ask the loop to stop at its next tick (safe from a signal handler or another
        thread): a policy's ending, or an operator's stop given to :attr:`commands`."""
        if self._stop_request is None:
            self._stop_request = ending
        self.clock.interrupt()
        if self._paced is not None:
            self._paced.wake()

    @property
    def stop_requested(self) -> Ending | None:
        """Why a stop was requested (an operator signal, a policy), or None."""
        return self._stop_request

    def run(self, duration_s: float | None) -> Ending:
        """Run until ``duration_s`` (None: until stopped); returns why it stopped."""
        self.t0_ns = self.clock.now_ns()
        ending = Ending(End.DURATION)
        try:
            paced = self.fleet.pacing == "frames"
            ending = (self._frame_ticks(duration_s) if paced else self._fixed_ticks(duration_s)) or ending
        except KeyboardInterrupt:
            ending = Ending(End.OPERATOR, "interrupted")
        except BaseException as exc:
            ending = Ending(End.ERROR, f"{type(exc).__name__}: {exc}")
            raise
        finally:
            self.stop_all(ending)
        return ending

    def _fixed_ticks(self, duration_s: float | None) -> Ending | None:
        """A tick every period, due on a grid from t0; a requested stop, or None at the end."""
        last_tick = None if duration_s is None else round(duration_s * self.fleet.rate_hz)
        deadline = self.t0_ns
        while last_tick is None or self.ticks <= last_tick:
            if self._stop_request:
                return self._stop_request
            self._apply_commands(deadline)
            self._tick(deadline)
            deadline += self.period_ns
            self.clock.sleep_until(deadline)
        return None

    def _frame_ticks(self, duration_s: float | None) -> Ending | None:
        """A tick as each new frame arrives, due at its arrival: no sooner than ``max_rate_hz``
        allows after the previous tick (frames meanwhile are coalesced into the newest), and
        no later than the pose timeout after it, frame or not (then the poses are stale and
        the gate holds the robots). The links' statuses are read just before the wait, so
        the frame meets a tick with only its own work left (they are at most one frame
        interval older than the frame; the tick records them as used)."""
        source = self._paced = pacing_source(self.source)
        end_ns = None if duration_s is None else self.t0_ns + round(duration_s * 1e9)
        earliest, floor = self.t0_ns, self.t0_ns + self.floor_ns
        while not self._stop_request:
            self.clock.sleep_until(earliest)
            links_read = self._read_links()  # needs no frame: read while the frame is on its way
            arrived = source.wait_frame(floor)
            if self._stop_request:
                return self._stop_request
            frame = self.source.latest()
            due = max(frame.receive_ns, earliest) if arrived else floor
            if end_ns is not None and due > end_ns:
                return None
            self._apply_commands(due)
            self._tick(due, frame, links_read)
            earliest, floor = due + self.min_period_ns, due + self.floor_ns
        return self._stop_request

    def _apply_commands(self, deadline_ns: int) -> None:
        """The operator's commands since the last tick, at the time of the tick due now."""
        if self.commands.pending:
            for event in self.commands.apply((deadline_ns - self.t0_ns) * 1e-9, self.safety):
                self.emit_event(event)

    def stop_all(self, ending: Ending) -> None:
        """Command every robot to stop, then close every link; never raises.

        Each link gets its own thread (stop, then close), so a stuck link delays no other
        robot's stop; each is waited for at most CLOSE_TIMEOUT_S.
        """
        grouped = {rid: g for g in (self._groups or ()) for rid in (self.ids[k] for k in g.rows)}
        alone = [(rid, link) for rid, link in self.links.items() if rid not in grouped]
        # a fleet-level group is in-process and never blocks: one worker stops all its robots
        batches = [[(self.ids[k], self.links[self.ids[k]]) for k in g.rows] for g in (self._groups or ())]
        workers = [
            threading.Thread(target=_stop_and_close, args=(rid, link), name=f"stop-{rid}", daemon=True)
            for rid, link in alone
        ] + [
            threading.Thread(target=_stop_and_close_all, args=(batch,), name=f"stop-group-{j}", daemon=True)
            for j, batch in enumerate(batches) if batch
        ]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join(timeout=CLOSE_TIMEOUT_S)
        level = "info" if ending.end in (End.DURATION, End.OPERATOR) else "error"
        self.emit_event(Event(self._t(), EventKind.STOP, str(ending), level=level, cause=ending.end))
        for sink in self.sinks:
            sink.on_stop(ending)

    # ------------------------------------------------------------------ one tick

    def step(self, deadline_ns: int) -> None:
        """Run one tick due at ``deadline_ns`` (clock ns), outside :meth:`run`'s pacing:
        for re-computing a recorded session tick by tick."""
        self._tick(deadline_ns)

    def _t(self) -> float:
        return (self.clock.now_ns() - self.t0_ns) * 1e-9

    def _tick(self, deadline_ns: int, frame: PoseFrame | None = None,
              links_read: tuple[LinkStatuses, Mapping[str, RobotStatus]] | None = None) -> None:
        """One tick due at ``deadline_ns``: a fixed tick's slot, a frame-paced tick's frame
        arrival (``frame`` and ``links_read``, read before it); t and lateness from it."""
        start_ns = self.clock.now_ns()
        work_start = time.perf_counter_ns()  # compute time is real time, even on a sim clock
        t = (deadline_ns - self.t0_ns) * 1e-9
        lateness_s = (start_ns - deadline_ns) * 1e-9
        if frame is None:
            frame = self.source.latest()
        fresh, age = self.poses.update(frame, start_ns)
        pose = self.poses.pose
        th = pose[:, 2]
        z = front_point(pose[:, 0], pose[:, 1], th, self.limits.l)
        statuses, link_status = links_read or self._read_links()
        seen = self.poses.seen
        sensed = z if np.count_nonzero(seen) == len(seen) else np.where(seen[:, None], z, np.nan)
        done = run_tick(self.law, self.safety, self.limits, TickInput(
            t, self.broadcast.heard(z, th), sensed, fresh, statuses, self._send_failed, lateness_s))
        self.broadcast = done.broadcast
        decision = done.decision
        self._send(done.v, done.w, decision.estop)
        for event in decision.events:
            self.emit_event(event)
        if decision.ending:
            self.request_stop(decision.ending)
        record = self._record(done, t, deadline_ns, start_ns, work_start, lateness_s, frame, fresh, age, statuses,
                              link_status)
        for sink in self.sinks:
            sink.on_tick(record)
        self.ticks += 1

    def _record(self, done: TickOutput, t: float, deadline_ns: int, start_ns: int, work_start: int,
                lateness_s: float, frame: PoseFrame, fresh: np.ndarray, age: np.ndarray, statuses: LinkStatuses,
                link_status: Mapping[str, RobotStatus]) -> TickRecord:
        """The tick's record; the all-pairs distances (n²/2) only if a sink wants them."""
        out, z, failed = done.law, self.broadcast.z, self._send_failed
        wanted = any(sink.needs_distances for sink in self.sinks)
        return TickRecord(
            tick=self.ticks, t=t, t_ns=deadline_ns, ref_p=out.reference.p, ref_v=out.reference.v,
            pose=self.poses.pose.copy(), pose_valid=fresh, pose_age_s=age, front=z,
            distances=pairwise_distances(z) if wanted else None, target=out.target, nominal=out.nominal,
            repulsive=out.repulsive, u=done.u, v=done.v, w=done.w, saturated=done.saturated, stopped=done.stopped,
            lateness_s=lateness_s, compute_s=(time.perf_counter_ns() - work_start) * 1e-9, now_ns=start_ns,
            frame=frame, link_status=link_status, link_arrays=statuses,
            send_failed=tuple(self.ids[k] for k in failed.nonzero()[0]) if np.count_nonzero(failed) else (),
            source_status=OnDemand(self.source.status), holds=done.decision.holds,
        )

    def _read_links(self) -> tuple[LinkStatuses, Mapping[str, RobotStatus]]:
        """Every link's status (its groups found at the first read, once the links connected)."""
        if self._groups is None:
            self._group_links()
        return self._statuses()

    def _group_links(self) -> None:
        """Sort the links into fleet-level groups (one call per group a tick) and the rest."""
        groups: dict[int, tuple] = {}
        single = []
        for k, rid in enumerate(self.ids):
            link = self.links[rid]
            fleet_links = link.fleet_links() if FLEET_LINKS in link.capabilities else None
            if fleet_links is None or fleet_links.member(rid) is not link:  # e.g. a wrapper
                single.append(k)
                continue
            entry = groups.setdefault(id(fleet_links), (fleet_links, [], []))
            entry[1].append(k)
            entry[2].append(fleet_links.ids.index(rid))
        self._groups = [_LinkGroup(*entry, len(self.ids)) for entry in groups.values()]
        self._single = single
        self._owner = {int(k): (g, int(j)) for g in self._groups for k, j in zip(g.rows, g.local)}

    def _statuses(self) -> tuple[LinkStatuses, Mapping[str, RobotStatus]]:
        """The gate's statuses and the record's robot id → status mapping."""
        if not self._groups:
            statuses = [self.links[rid].status() for rid in self.ids]
            return LinkStatuses.of(statuses), dict(zip(self.ids, statuses))
        n = len(self.ids)
        objects: list[RobotStatus | None] = [None] * n
        if len(self._groups) == 1 and self._groups[0].whole:  # one group of every robot: its arrays as they are
            g = self._groups[0]
            a = g.links.statuses()
            out = LinkStatuses(np.asarray(a["lost"], bool), np.asarray(a["connected"], bool),
                               np.asarray(a["battery_v"], float), np.asarray(a["stalled"], bool),
                               np.asarray(a["motors_enabled"], bool))
            return out, StatusView(self.ids, self._index, objects, self._owner, {g: a})
        out = LinkStatuses.empty(n)
        arrays = {}
        for g in self._groups:
            a = arrays[g] = g.links.statuses()
            out.connected[g.rows] = a["connected"][g.local]
            out.lost[g.rows] = a["lost"][g.local]
            out.battery_v[g.rows] = a["battery_v"][g.local]
            out.stalled[g.rows] = a["stalled"][g.local]
            out.motors[g.rows] = a["motors_enabled"][g.local]
        if self._single:
            ones = [self.links[self.ids[k]].status() for k in self._single]
            part = LinkStatuses.of(ones)
            rows = np.array(self._single, dtype=np.intp)
            for name in ("connected", "lost", "battery_v", "stalled", "motors"):
                getattr(out, name)[rows] = getattr(part, name)
            if part.counters is not None:
                counters = [None] * n
                for k, c in zip(self._single, part.counters):
                    counters[k] = c
                out = LinkStatuses(out.lost, out.connected, out.battery_v, out.stalled, out.motors, counters)
            for k, status in zip(self._single, ones):
                objects[k] = status
        return out, StatusView(self.ids, self._index, objects, self._owner, arrays)

    def _send(self, v: np.ndarray, w: np.ndarray, estop: list[int]) -> None:
        """Send every command; a link that fails is reported to the gate next tick."""
        for k in estop:  # a group's robot with an e-stop: the e-stop alone, its zero goes with the group
            link = self.links[self.ids[k]]
            if k in self._owner and ESTOP in link.capabilities:
                try:
                    link.estop()
                except FleetError as exc:
                    log.warning("e-stop failed", robot=self.ids[k], error=str(exc))
        for g in self._groups or ():
            try:
                mine = (v, w) if g.whole else (v[g.rows], w[g.rows])
                failed = np.asarray(g.links.send(g.local, *mine), dtype=bool)
            except FleetError as exc:
                log.warning("send failed", robots=[self.ids[k] for k in g.rows], error=str(exc))
                failed = np.ones(len(g.rows), dtype=bool)
            if np.count_nonzero(failed) or np.count_nonzero(self._send_failed if g.whole else self._send_failed[g.rows]):
                for k in g.rows[failed & ~self._send_failed[g.rows]]:
                    log.warning("send failed", robot=self.ids[k], error="link closed")
                self._send_failed[g.rows] = failed
        stops = set(estop)
        for k in (range(len(self.ids)) if self._groups is None else self._single):
            self._send_one(k, v, w, estop=k in stops)

    def _send_one(self, k: int, v: np.ndarray, w: np.ndarray, estop: bool) -> None:
        rid = self.ids[k]
        link = self.links[rid]
        try:
            if estop and ESTOP in link.capabilities:
                link.estop()
            link.send(v[k], w[k])
            self._send_failed[k] = False
        except FleetError as exc:
            if not self._send_failed[k]:
                log.warning("send failed", robot=rid, error=str(exc))
            self._send_failed[k] = True

    def emit_event(self, event: Event) -> None:
        """Log an event and hand it to every sink."""
        if self.log_events:
            log.info(event.kind.value, reason=event.reason, robots=list(event.robots), t=round(event.t, 3))
        for sink in self.sinks:
            sink.on_event(event)


def pacing_source(source: PoseSource) -> FramePaced:
    """The pose source as one that paces the loop (``pacing: frames``), or a FleetError."""
    paced = frame_paced(source)
    if paced is None:
        raise FleetError(f"pacing: frames needs a pose source that signals its frames; "
                         f"{type(source).__name__} does not (set pacing: fixed)")
    return paced


def _stop_and_close_all(batch: list[tuple[str, RobotLink]]) -> None:
    for robot_id, link in batch:
        _stop_and_close(robot_id, link)


def _stop_and_close(robot_id: str, link: RobotLink) -> None:
    for what, action in (("stop", link.stop), ("close", link.close)):
        try:
            action()
        except Exception as exc:  # a failing link must not keep the others moving
            log.warning(f"{what} failed", robot=robot_id, error=str(exc))
