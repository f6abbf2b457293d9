"""Reassembles a distributed run into the central loop's ticks, for any sink (the recorder).

Every agent publishes its row of tick k in its message on ``<prefix>/agent/<id>``. A tick
is handed to the sinks once every robot's row has arrived, or once a row ``LATE_TICKS``
ticks newer has; the rows wait on Zenoh's threads, and the collector's thread is woken once
per tick, then takes each row's numbers straight into the tick's arrays. A row that never
came is recorded as missing: its command unknown (NaN), its agent ``{"missing": true}``,
and its pose the world's of that very tick in a dry run, unknown (NaN) in the lab; never
another tick's or another source's position.

In a dry run (frames from ``fleetctl world``, numbered by tick) the recorded poses and front
points are the robots' true ones at each tick, so the verdict judges where the robots were;
how far each agent's own view was from them is kept as ``seen_front_error_m``. The rows
keep what each agent broadcast (front point, fed-forward velocity, heading, turn rate) and
the delays it measured (pose age; every neighbour's broadcast age and tick lag, in the
tick's ``source_status["agents"]``, which the recorder writes to ``/fleet/status``).
"""

from __future__ import annotations

import functools
import math
import queue
import threading
import time

import numpy as np
import structlog

from fleetctl.agents.wire import LINK_CONNECTED, LINK_LOST, MOTORS_ENABLED, POSE_VALID, SATURATED, SEND_FAILED, STOPPED
from fleetctl.agents.wire import FrameMsg, Keys, RowMsg, loads
from fleetctl.config import Fleet
from fleetctl.control.geometry import pairwise_distances
from fleetctl.control.kinematics import front_point
from fleetctl.control.reference import trajectory_point
from fleetctl.reasons import End, Ending, cause_of, event_kind
from fleetctl.records import Event, RunInfo, TickRecord
from fleetctl.sinks.telemetry import fleet_prefix
from fleetctl.types import BodyPose, PoseFrame, RobotStatus

log = structlog.get_logger(__name__)

#: A tick is completed with the rows that arrived once a row this many ticks newer arrives.
LATE_TICKS = 25
#: The world's frames kept for ticks not yet recorded (a recorder this far behind drops the oldest).
KEEP_FRAMES = 100_000


class Collector:
    """Subscribes to a distributed run and feeds ``sinks`` ticks and events in order."""

    def __init__(self, fleet: Fleet, fleet_text: str, session, sinks, dry_run: bool = False):
        self.fleet, self.session, self.sinks = fleet, session, list(sinks)
        self.keys = Keys(fleet_prefix(fleet.telemetry, fleet.name))
        self.ids = tuple(r.id for r in fleet.robots)
        self.index = {rid: k for k, rid in enumerate(self.ids)}
        self.l = np.array([fleet.limit(r, "l") for r in fleet.robots])
        self._bodies = [r.body_key for r in fleet.robots]
        self.period_ns = round(1e9 / fleet.rate_hz)
        self.fleet_text, self.dry_run = fleet_text, dry_run
        self._law, self._trajectory = fleet.build_law(), fleet.trajectory
        # rows by tick, then by robot (index in the fleet file), as they arrive: filled on
        # Zenoh's threads, handed to the collector's thread once a tick is ready (_on_tick)
        self._rows: dict[int, dict[int, RowMsg]] = {}
        self.truth = dry_run  # frames come from `fleetctl world`, numbered by tick
        self._truth: dict[int, FrameMsg] = {}
        self._lock = threading.Lock()
        self._items: queue.Queue = queue.Queue()
        self._newest = -1
        self._emitted = -1
        self.t0_mono: int | None = None
        self.stopped_agents: set[str] = set()
        self.ticks = 0
        self.missing = 0  # rows an agent did not send
        self._row_rx = time.monotonic()  # when the newest row arrived
        self._started = False
        self._distances = any(getattr(sink, "needs_distances", True) for sink in self.sinks)  # a writer draws its own

    def open(self) -> None:
        s, k = self.session, self.keys
        self._subs = [
            s.declare_subscriber(k.all_agents, self._on_tick),
            s.declare_subscriber(k.events, self._on_event),
            s.declare_subscriber(k.poses, self._on_frame),
            s.declare_subscriber(k.start, self._on_start),
        ]
        self._token = s.liveliness().declare_token(k.alive_token("recorder", self.fleet.name))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._token.undeclare()

    # Zenoh's threads: parse, then queue for the collector's own thread.
    def _on_start(self, sample) -> None:
        o = loads(sample.payload.to_bytes()) or {}
        if isinstance(o.get("t0_ns"), int):
            from fleetctl.agents.links import wall_to_mono_ns

            self._items.put(("start", wall_to_mono_ns(o["t0_ns"])))

    def _on_frame(self, sample) -> None:
        if not self.truth:
            return
        msg = FrameMsg.decode(sample.payload.to_bytes(), len(self.ids))
        if msg is not None and msg.frame >= 0:
            with self._lock:  # the world's poses of tick msg.frame, until that tick is recorded
                if msg.frame > self._emitted:
                    self._truth[msg.frame] = msg
                while len(self._truth) > KEEP_FRAMES:
                    del self._truth[min(self._truth)]

    def _on_tick(self, sample) -> None:
        """Keep the row with its tick's; wake the collector's thread once per tick, when the
        tick has every robot's row or a row LATE_TICKS newer has come (not once per row)."""
        row = RowMsg.decode(sample.payload.to_bytes(), len(self.ids))
        if row is None or row.tick < 0:  # tick −1: an announcement before the start
            return
        self._row_rx = time.monotonic()
        with self._lock:
            rows = self._rows.setdefault(row.tick, {})
            rows[row.robot] = row
            self._newest = max(self._newest, row.tick)
            ready = len(rows) == len(self.ids) or self._newest - min(self._rows) >= LATE_TICKS
        if ready:
            self._items.put(("rows", None))

    def _on_event(self, sample) -> None:
        o = loads(sample.payload.to_bytes())
        if o is not None:
            self._items.put(("event", o))

    # The collector's thread.
    def run(self, done: threading.Event, idle_s: float | None = None) -> Ending:
        """Feed the sinks until ``done`` is set or every agent has stopped, then finish the
        pending ticks; ``idle_s``: also end after that long without a row arriving (however
        long the sinks take with the ones that did)."""
        while True:
            try:
                kind, value = self._items.get(timeout=0.05)
            except queue.Empty:
                kind = None
            if kind == "start" and self.t0_mono is None:
                self.t0_mono = value
                self._start()
            elif kind == "rows":
                self._ready()
            elif kind == "event":
                self._event(value)
            idle = idle_s is not None and self._started and time.monotonic() - self._row_rx > idle_s
            if done.is_set() or len(self.stopped_agents) == len(self.ids) or (idle and self._items.empty()):
                break
        while not self._items.empty():  # what arrived before the end
            kind, value = self._items.get_nowait()
            if kind == "event":
                self._event(value)
        self._ready(everything=True)
        ending = Ending(End.OPERATOR, "recorder stopped") if done.is_set() else Ending(End.DURATION)
        self._finish(ending)
        return ending

    def _start(self) -> None:
        # a lab run's agents are on the wall clock; a dry run's may be in lock-step
        info = RunInfo.of(self.fleet, self.fleet_text, ("zenoh", "zenoh"), self.dry_run, self.t0_mono,
                          realtime=not self.dry_run)
        for sink in self.sinks:
            sink.on_start(info)
        self._started = True

    def _finish(self, ending: Ending) -> None:
        if not self._started:
            return
        for sink in self.sinks:
            sink.on_stop(ending)

    def _ready(self, everything: bool = False) -> None:
        with self._lock:
            if not self._rows:
                return
        if not self._started:
            self.t0_mono = self.t0_mono or time.monotonic_ns()
            self._start()
        self._flush(everything)

    def _next(self, everything: bool) -> tuple[int, dict[int, RowMsg]] | None:
        """The oldest tick that is ready (every row in, or LATE_TICKS behind the newest row;
        any, at the end), taken out of the arriving rows; None if none is."""
        with self._lock:
            while self._rows:
                k = min(self._rows)
                rows = self._rows[k]
                if k <= self._emitted:  # rows later than their tick's completion
                    del self._rows[k]
                    continue
                if not (len(rows) == len(self.ids) or everything or self._newest - k >= LATE_TICKS):
                    return None
                del self._rows[k]
                return k, rows
        return None

    def _flush(self, everything: bool = False) -> None:
        while (ready := self._next(everything)) is not None:
            k, rows = ready
            # a tick no agent sent a row of: every row missing
            gap = range(self._emitted + 1, k) if self._emitted >= 0 else range(0)
            self._emitted = k
            for record in [*(self._record(g, {}) for g in gap), self._record(k, rows)]:
                self.ticks += 1
                for sink in self.sinks:
                    sink.on_tick(record)

    def _record(self, k: int, rows: dict[int, RowMsg]) -> TickRecord:
        with self._lock:
            truth = self._truth.pop(k, None)
            for old in [f for f in self._truth if f < k]:
                del self._truth[old]
        c = _Columns(self.ids, rows)
        self.missing += len(self.ids) - len(rows)
        seen_front = c.front.copy()
        if truth is not None:  # where the robots were, not where their agents saw them
            c.pose[:] = truth.pose
            c.front[:] = front_point(truth.pose[:, 0], truth.pose[:, 1], truth.pose[:, 2], self.l)
            off = seen_front - c.front
            for j, error in enumerate(np.hypot(off[:, 0], off[:, 1]).tolist()):
                if j in rows:
                    c.agents[self.ids[j]]["seen_front_error_m"] = error
        elif self.truth:  # the world's frame of this tick never came: only a row that saw it knows
            for j in range(len(self.ids)):
                if j not in rows or rows[j].frame != k:
                    c.pose[j], c.front[j] = math.nan, math.nan
        # An agent knows only its neighbours' positions; a target that needs the whole
        # fleet (a follower's W z_L) is the law's, from the recorded front points.
        c.target = self._law.complete_target(c.front, c.target)
        if not math.isfinite(c.ref[0]) and self._trajectory is not None:  # no row: m(t) is the fleet's, whoever computes it
            ref = trajectory_point(self._trajectory, k * self.period_ns * 1e-9)
            c.ref = [*map(float, ref.p), *map(float, ref.v)]
        t_ns = (self.t0_mono or 0) + k * self.period_ns
        known = np.isfinite(c.pose).all(axis=1).tolist()
        bodies = {body: BodyPose(*p, ok) for body, p, ok in zip(self._bodies, c.pose.tolist(), known)}
        return TickRecord(
            tick=k, t=k * self.period_ns * 1e-9, t_ns=t_ns, ref_p=np.array(c.ref[:2]), ref_v=np.array(c.ref[2:]),
            pose=c.pose, pose_valid=c.valid, pose_age_s=c.age, front=c.front,
            distances=pairwise_distances(c.front) if self._distances else None,
            target=c.target, nominal=c.nominal, repulsive=c.repulsive, u=c.u, v=c.v, w=c.w, saturated=c.saturated,
            stopped=c.stopped, lateness_s=c.lateness, compute_s=c.compute, now_ns=t_ns,
            frame=PoseFrame(bodies, t_ns, t_ns, k), link_status=c.statuses, send_failed=tuple(c.failed),
            source_status={"agents": c.agents, "rows": len(rows)},
        )

    def _event(self, o: dict) -> None:
        try:
            event = Event(float(o["t"]), event_kind(o["kind"]), str(o["reason"]), tuple(o.get("robots") or ()),
                          str(o.get("level", "info")), cause_of(o.get("cause")), dict(o.get("data") or {}))
        except (KeyError, TypeError, ValueError):
            return
        by = event.data.get("by", "")
        if event.kind.value == "stop" and str(by).startswith("agent/"):
            self.stopped_agents.add(by.split("/", 1)[1])
        if not self._started:
            return
        for sink in self.sinks:
            sink.on_event(event)


class _Columns:
    """One tick of the fleet from the agents' rows: their numbers straight into one n×24
    array, in the wire's order (a robot without a row is missing: its numbers unknown)."""

    def __init__(self, ids: tuple[str, ...], rows: dict[int, RowMsg]):
        n = len(ids)
        num, flags = np.full((n, 24), np.nan), np.zeros(n, np.uint8)
        for j, row in rows.items():
            num[j], flags[j] = row.numbers, row.flags
        self.pose, self.front, self.target = num[:, 0:3].copy(), num[:, 3:5].copy(), num[:, 5:7].copy()
        self.nominal, self.repulsive, self.u = num[:, 7:9].copy(), num[:, 9:11].copy(), num[:, 11:13].copy()
        self.v, self.w, self.age = num[:, 13].copy(), num[:, 14].copy(), num[:, 15].copy()
        self.valid, self.saturated, self.stopped = (flags & POSE_VALID) != 0, (flags & SATURATED) != 0, (flags & STOPPED) != 0
        self.ref = [math.nan] * 4
        self.lateness = self.compute = 0.0
        self.statuses: dict[str, RobotStatus] = {}
        self.agents: dict[str, dict] = {}
        self.failed: list[str] = []
        for j, rid in enumerate(ids):
            if j in rows:
                self._take(ids, rid, rows[j], num[j].tolist())
            else:
                self.statuses[rid] = RobotStatus(detail="no row from its agent")
                self.agents[rid] = {"missing": True}

    def _take(self, ids: tuple[str, ...], rid: str, row: RowMsg, r: list[float]) -> None:
        """What an agent's row says beyond its numbers: the first reference of the tick, the
        worst lateness and compute time, its link, and whom it heard how late."""
        if not math.isfinite(self.ref[0]):
            self.ref = r[18:22]
        self.lateness, self.compute = max(self.lateness, r[16]), max(self.compute, r[17])
        f = row.flags
        self.statuses[rid] = _status(f & _LINK_FLAGS, r[22] if math.isfinite(r[22]) else math.inf,
                                     r[23] if math.isfinite(r[23]) else None, row.detail)
        if f & SEND_FAILED:
            self.failed.append(rid)
        self.agents[rid] = {"heard_age_s": {ids[j]: age for j, age, _ in row.heard},
                            "heard_lag_ticks": {ids[j]: lag for j, _, lag in row.heard},
                            "pose_age_s": r[15], "holds": row.holds.split(",") if row.holds else [], "lateness_s": r[16]}


_LINK_FLAGS = LINK_CONNECTED | LINK_LOST | MOTORS_ENABLED


@functools.lru_cache(maxsize=256)
def _status(flags: int, link_age_s: float, battery_v: float | None, detail: str) -> RobotStatus:
    """A row's link status: one frozen object per distinct value, for a link says the
    same thing tick after tick."""
    return RobotStatus(connected=bool(flags & LINK_CONNECTED), lost=bool(flags & LINK_LOST), link_age_s=link_age_s,
                       battery_v=battery_v, motors_enabled=bool(flags & MOTORS_ENABLED), detail=detail)
