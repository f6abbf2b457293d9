"""Reassembles a distributed run into the central loop's ticks, for any sink (the recorder).

Every agent publishes its row of tick k on ``<prefix>/agent/<id>/tick``. A tick is handed
to the sinks once every robot's row has arrived, or ``LATE_TICKS`` ticks later with the
missing rows filled from the robot's newest pose (marked stopped: its agent is silent).
In a dry run (poses from ``fleetctl world``, numbered by tick) the recorded poses and front
points are the robots' true ones at each tick, so the verdict judges where the robots were;
how far each agent's own view was from them is kept as ``seen_front_error_m``. The rows keep what each agent broadcast (front point, fed-forward velocity, heading, turn
rate) and the delays it measured (pose age; every neighbour's broadcast age and tick lag,
in the tick's ``source_status["agents"]``, which the recorder writes to ``/fleet/status``).
"""

from __future__ import annotations

import math
import queue
import threading
import time

import numpy as np
import structlog

from fleetctl.agents.wire import Keys, PoseMsg, loads, num
from fleetctl.config import Fleet
from fleetctl.control.geometry import pairwise_distances
from fleetctl.control.kinematics import front_point
from fleetctl.reasons import End, Ending, cause_of, event_kind
from fleetctl.sinks.base import Event, RunInfo, TickRecord
from fleetctl.sinks.telemetry import fleet_prefix
from fleetctl.types import BodyPose, PoseFrame, RobotStatus

log = structlog.get_logger(__name__)

#: A tick is completed with the rows that arrived once a row this many ticks newer arrives.
LATE_TICKS = 25


def _vec(row: dict, key: str, size: int = 2) -> list[float]:
    v = row.get(key)
    return [num(c) for c in v] if isinstance(v, list) and len(v) == size else [math.nan] * size


class Collector:
    """Subscribes to a distributed run and feeds ``sinks`` ticks and events in order."""

    def __init__(self, fleet: Fleet, fleet_text: str, session, sinks, dry_run: bool = False):
        self.fleet, self.session, self.sinks = fleet, session, list(sinks)
        self.keys = Keys(fleet_prefix(fleet.telemetry, fleet.name))
        self.ids = tuple(r.id for r in fleet.robots)
        self.index = {rid: k for k, rid in enumerate(self.ids)}
        self.l = np.array([fleet.limit(r, "l") for r in fleet.robots])
        self.period_ns = round(1e9 / fleet.rate_hz)
        self.fleet_text, self.dry_run = fleet_text, dry_run
        graph = fleet.compiled_graph()
        self._w, self._followers, self._leaders = graph.containment_matrix(), graph.followers, graph.leaders
        self._rows: dict[int, dict[str, dict]] = {}
        self._poses: dict[str, PoseMsg] = {}
        self.truth = dry_run  # poses come from `fleetctl world`, numbered by tick
        self._truth: dict[int, dict[str, PoseMsg]] = {}
        self._lock = threading.Lock()
        self._items: queue.Queue = queue.Queue()
        self._newest = -1
        self._emitted = -1
        self.t0_mono: int | None = None
        self.stopped_agents: set[str] = set()
        self.ticks = 0
        self.filled = 0  # rows of silent agents
        self.skipped = 0  # rows of ticks an agent skipped, carried from its previous row
        self._last: dict[str, dict] = {}
        self._started = False

    def open(self) -> None:
        s, k = self.session, self.keys
        self._subs = [
            s.declare_subscriber(k.all_ticks, self._on_tick),
            s.declare_subscriber(k.events, self._on_event),
            s.declare_subscriber(k.all_poses, self._on_pose),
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
            from fleetctl.agents.agent import wall_to_mono_ns

            self._items.put(("start", wall_to_mono_ns(o["t0_ns"])))

    def _on_pose(self, sample) -> None:
        msg = PoseMsg.decode(sample.payload.to_bytes())
        if msg is not None and msg.robot in self.index:
            with self._lock:
                self._poses[msg.robot] = msg
                if self.truth:  # the world's pose of grid tick msg.frame
                    self._truth.setdefault(msg.frame, {})[msg.robot] = msg
                    while len(self._truth) > 4 * LATE_TICKS:
                        del self._truth[min(self._truth)]

    def _on_tick(self, sample) -> None:
        row = loads(sample.payload.to_bytes())
        if row is None or row.get("id") not in self.index or not isinstance(row.get("tick"), int):
            return
        self._items.put(("row", row))

    def _on_event(self, sample) -> None:
        o = loads(sample.payload.to_bytes())
        if o is not None:
            self._items.put(("event", o))

    # The collector's thread.
    def run(self, done: threading.Event, idle_s: float | None = None) -> Ending:
        """Feed the sinks until ``done`` is set or every agent has stopped, then finish the
        pending ticks; ``idle_s``: also end after that long without a row."""
        last_row = time.monotonic()
        while True:
            try:
                item = self._items.get(timeout=0.05)
            except queue.Empty:
                item = None
            if item is not None:
                kind, value = item
                if kind == "start" and self.t0_mono is None:
                    self.t0_mono = value
                    self._start()
                elif kind == "row":
                    last_row = time.monotonic()
                    self._row(value)
                elif kind == "event":
                    self._event(value)
            if done.is_set() or len(self.stopped_agents) == len(self.ids) or (
                    idle_s is not None and self._started and time.monotonic() - last_row > idle_s):
                break
        while not self._items.empty():  # what arrived before the end
            kind, value = self._items.get_nowait()
            if kind == "row":
                self._row(value)
            elif kind == "event":
                self._event(value)
        self._flush(everything=True)
        ending = Ending(End.OPERATOR, "recorder stopped") if done.is_set() else Ending(End.DURATION)
        self._finish(ending)
        return ending

    def _start(self) -> None:
        info = RunInfo.of(self.fleet, self.fleet_text, ("zenoh", "zenoh"), self.dry_run, self.t0_mono)
        for sink in self.sinks:
            sink.on_start(info)
        self._started = True

    def _finish(self, ending: Ending) -> None:
        if not self._started:
            return
        for sink in self.sinks:
            sink.on_stop(ending)

    def _row(self, row: dict) -> None:
        if not self._started:
            self.t0_mono = self.t0_mono or time.monotonic_ns()
            self._start()
        k = row["tick"]
        if k <= self._emitted:
            return  # a row later than its tick's completion
        self._rows.setdefault(k, {})[row["id"]] = row
        self._newest = max(self._newest, k)
        self._flush()

    def _flush(self, everything: bool = False) -> None:
        while self._rows:
            k = min(self._rows)
            rows = self._rows[k]
            if not (len(rows) == len(self.ids) or everything or self._newest - k >= LATE_TICKS):
                return
            del self._rows[k]
            # a tick every agent skipped: each robot kept its last command (rows carried)
            gap = range(self._emitted + 1, k) if self._emitted >= 0 else range(0)
            self._emitted = k
            for record in [*(self._record(g, {}) for g in gap), self._record(k, rows)]:
                self.ticks += 1
                for sink in self.sinks:
                    sink.on_tick(record)

    def _record(self, k: int, rows: dict[str, dict]) -> TickRecord:
        n = len(self.ids)
        pose, front = np.full((n, 3), np.nan), np.full((n, 2), np.nan)
        target, nominal, repulsive, u = (np.zeros((n, 2)) for _ in range(4))
        v, w = np.zeros(n), np.zeros(n)
        valid, saturated, stopped = np.zeros(n, bool), np.zeros(n, bool), np.ones(n, bool)
        age = np.full(n, math.nan)
        ref = [math.nan] * 4
        lateness = compute = 0.0
        statuses, agents, failed = {}, {}, []
        for j, rid in enumerate(self.ids):
            row = rows.get(rid)
            if row is None and rid in self._last and k - self._last[rid]["tick"] <= LATE_TICKS:
                # a tick its agent skipped (starved): the robot keeps its last command, as it does
                with self._lock:
                    msg = self._poses.get(rid)
                row = dict(self._last[rid])
                if msg is not None:
                    row["pose"] = [msg.x, msg.y, msg.theta]
                    row["front"] = front_point(msg.x, msg.y, msg.theta, self.l[j]).tolist()
                row["lateness_s"] = row["compute_s"] = 0.0
                self.skipped += 1
            elif row is None:
                with self._lock:
                    msg = self._poses.get(rid)
                if msg is not None:  # its agent is silent: where the robot is, stopped
                    pose[j] = (msg.x, msg.y, msg.theta)
                    front[j] = front_point(msg.x, msg.y, msg.theta, self.l[j])
                statuses[rid] = RobotStatus(connected=False, lost=True, detail="agent silent")
                agents[rid] = {"silent": True}
                self.filled += 1
                continue
            else:
                self._last[rid] = row
            pose[j] = _vec(row, "pose", 3)
            front[j], target[j] = _vec(row, "front"), _vec(row, "target")
            nominal[j], repulsive[j], u[j] = _vec(row, "nominal"), _vec(row, "repulsive"), _vec(row, "u")
            v[j], w[j] = num(row.get("v")), num(row.get("w"))
            valid[j], saturated[j], stopped[j] = bool(row.get("pose_valid")), bool(row.get("saturated")), bool(row.get("stopped"))
            age[j] = num(row.get("pose_age_s"))
            if not math.isfinite(ref[0]) and rid in rows:  # a carried row's reference is its own tick's
                ref = _vec(row, "ref", 4)
            lateness = max(lateness, num(row.get("lateness_s")) or 0.0)
            compute = max(compute, num(row.get("compute_s")) or 0.0)
            link = row.get("link") or {}
            statuses[rid] = RobotStatus(connected=bool(link.get("connected")), lost=bool(link.get("lost")),
                                        link_age_s=num(link.get("link_age_s")) if link.get("link_age_s") is not None else math.inf,
                                        battery_v=link.get("battery_v"), motors_enabled=bool(link.get("motors_enabled")),
                                        detail=str(link.get("detail", "")))
            if row.get("send_failed"):
                failed.append(rid)
            agents[rid] = {"heard_age_s": row.get("heard_age_s", {}), "heard_lag_ticks": row.get("heard_lag_ticks", {}),
                           "pose_age_s": row.get("pose_age_s"), "holds": row.get("holds", []),
                           "lateness_s": row.get("lateness_s")}
        with self._lock:
            truth = self._truth.get(k, {})
        seen_front = front.copy()
        for rid, msg in truth.items():  # where the robots were, not where their agents saw them
            j = self.index[rid]
            pose[j] = (msg.x, msg.y, msg.theta)
            front[j] = front_point(msg.x, msg.y, msg.theta, self.l[j])
            agents[rid]["seen_front_error_m"] = float(np.hypot(*(seen_front[j] - front[j]))) if rid in rows else None
        # A follower's agent knows only its neighbours' positions; its containment point
        # W z_L (all leaders) is computed here, from the recorded leaders.
        target[self._followers] = self._w @ front[self._leaders]
        t_ns = (self.t0_mono or 0) + k * self.period_ns
        bodies = {self.fleet.robot(rid).body_key: BodyPose(*map(float, pose[j]), bool(np.isfinite(pose[j]).all()))
                  for j, rid in enumerate(self.ids)}
        frame = PoseFrame(bodies, t_ns, t_ns, k)
        return TickRecord(
            tick=k, t=k * self.period_ns * 1e-9, t_ns=t_ns, ref_p=np.array(ref[:2]), ref_v=np.array(ref[2:]),
            pose=pose, pose_valid=valid, pose_age_s=age, front=front, distances=pairwise_distances(front),
            target=target, nominal=nominal, repulsive=repulsive, u=u, v=v, w=w, saturated=saturated,
            stopped=stopped, lateness_s=lateness, compute_s=compute, now_ns=t_ns, frame=frame,
            link_status=statuses, send_failed=tuple(failed), source_status={"agents": agents, "rows": len(rows)},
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
