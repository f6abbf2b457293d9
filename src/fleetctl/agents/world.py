"""The simulated robots of a distributed dry run, and the pose publisher of a lab run.

``World`` runs the fleet's simulated adapters (the ``sim`` pose source and links, found
through the registry like any adapter) behind Zenoh: commands in on
``<prefix>/cmd_vel/<id>``, poses out on ``<prefix>/pose/<id>``. Like an AmigoBot's
watchdog, a robot whose commands stop for ``telemetry.watchdog_s`` is stopped.

``PosePublisher`` turns one pose frame into the per-robot pose messages (own pose and the
front points within d + w, the robot's simulated sensor); ``fleetctl poses`` uses it on
the lab's NatNet source.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import replace

import numpy as np
import structlog

from fleetctl.agents.wire import Keys, PoseMsg, loads
from fleetctl.config import Fleet
from fleetctl.control.kinematics import front_point
from fleetctl.reasons import End, Ending, Hold
from fleetctl.session.adapters import open_adapters
from fleetctl.session.clock import MonotonicClock, SimClock
from fleetctl.sinks.base import Event
from fleetctl.sinks.telemetry import fleet_prefix
from fleetctl.types import PoseFrame

log = structlog.get_logger(__name__)

#: The world publishes poses this long before each tick of the grid, so agents use a fresh one, s.
POSE_LEAD_S = 0.003


class PosePublisher:
    """Publishes a frame as ``<prefix>/pose/<id>`` messages, one per robot."""

    def __init__(self, fleet: Fleet, session, keys: Keys):
        self.ids = [r.id for r in fleet.robots]
        self.bodies = [r.body_key for r in fleet.robots]
        self.l = np.array([fleet.limit(r, "l") for r in fleet.robots])
        self.radius = fleet.avoidance.d + fleet.avoidance.width
        self._pubs = [session.declare_publisher(keys.pose(rid)) for rid in self.ids]
        self.published = 0

    def publish(self, frame: PoseFrame, now_ns: int) -> None:
        bodies = [frame.bodies.get(b) for b in self.bodies]
        ok = np.array([b is not None and b.valid for b in bodies])
        pose = np.array([(b.x, b.y, b.theta) if b is not None else (math.nan,) * 3 for b in bodies])
        z = front_point(pose[:, 0], pose[:, 1], pose[:, 2], self.l)
        dist = np.hypot(z[:, None, 0] - z[None, :, 0], z[:, None, 1] - z[None, :, 1])
        age, stamp = (now_ns - frame.capture_ns) * 1e-9, time.time_ns()
        for k, rid in enumerate(self.ids):
            near = ok & (dist[k] < self.radius)
            near[k] = False
            sensed = {self.ids[j]: (float(z[j, 0]), float(z[j, 1])) for j in np.flatnonzero(near)}
            x, y, th = pose[k]
            msg = PoseMsg(rid, float(x), float(y), float(th), bool(ok[k]), age, stamp, frame.frame_number, sensed)
            self._pubs[k].put(msg.encode())
        self.published += 1

    def close(self) -> None:
        for pub in self._pubs:
            pub.undeclare()


class World:
    """Simulated robots over Zenoh at ``fleet.rate_hz``; ``run`` until ``stop``."""

    def __init__(self, fleet: Fleet, session, watchdog_s: float | None = None):
        self.fleet, self.session = fleet, session
        self.keys = Keys(fleet_prefix(fleet.telemetry, fleet.name))
        self.wall = MonotonicClock()
        self.sim = SimClock()  # the robots' time, stepped one period at a time on the agents' grid
        self.source, self.links, _, _ = open_adapters(fleet, self.sim, dry_run=True)
        self.watchdog_ns = round((watchdog_s or fleet.telemetry.watchdog_s) * 1e9)
        self.period_ns = round(1e9 / fleet.rate_hz)
        self._lock = threading.Lock()
        self._cmd = {rid: (0.0, 0.0, -1) for rid in self.links}  # newest (v, w, tick) received
        self._last_cmd = {rid: None for rid in self.links}  # wall ns of its arrival
        self._watchdog_tripped = {rid: False for rid in self.links}
        self._stopped = False
        self._t0_mono: int | None = None
        self._stop: Ending | None = None
        self.step = 0  # the grid tick whose pose was published last
        self.watchdog_stops: list[str] = []
        self.commands = 0
        self.late_commands = 0

    def open(self) -> None:
        self.source.start()
        for link in self.links.values():
            link.connect()
        self.poses = PosePublisher(self.fleet, self.session, self.keys)
        self._events = self.session.declare_publisher(self.keys.events)
        self._subs = [
            self.session.declare_subscriber(self.keys.all_cmd_vel, self._on_cmd),
            self.session.declare_subscriber(self.keys.start, self._on_start),
            self.session.declare_subscriber(self.keys.stop, self._on_stop),
        ]
        self._token = self.session.liveliness().declare_token(self.keys.alive_token("world", self.fleet.name))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._token.undeclare()
        with self._lock:
            for link in self.links.values():
                link.close()
            self.source.close()
        self.poses.close()
        self._events.undeclare()

    def request_stop(self, ending: Ending) -> None:
        if self._stop is None:
            self._stop = ending
        self.wall.interrupt()

    def _on_cmd(self, sample) -> None:
        rid = self.keys.robot_of(sample.key_expr)
        o = loads(sample.payload.to_bytes())
        if rid not in self.links or o is None:
            return
        try:
            v, w, tick = float(o["v"]), float(o["w"]), int(o.get("tick", -1))
        except (KeyError, TypeError, ValueError):
            return
        if not (math.isfinite(v) and math.isfinite(w)):
            v = w = 0.0
        with self._lock:
            self._cmd[rid] = (v, w, tick)
            self._last_cmd[rid] = self.wall.now_ns()
            self._watchdog_tripped[rid] = False
            self.commands += 1

    def _on_start(self, sample) -> None:
        o = loads(sample.payload.to_bytes()) or {}
        if isinstance(o.get("t0_ns"), int) and self._t0_mono is None:
            from fleetctl.agents.links import wall_to_mono_ns

            self._t0_mono = wall_to_mono_ns(o["t0_ns"])
            self.wall.interrupt()

    def _on_stop(self, _sample) -> None:
        # The robots' own stop, whatever the agents do: from the next step on, no robot moves.
        with self._lock:
            self._stopped = True

    def run(self) -> Ending:
        """Publish the start poses each period until the start, then step on the grid: at
        t0 + k·period − POSE_LEAD_S the robots move from t_{k−1} to t_k with the commands
        of tick k − 1 (the newest received) and the poses of t_k go out."""
        lead = round(POSE_LEAD_S * 1e9)
        deadline = self.wall.now_ns()
        try:
            while self._stop is None:
                now = self.wall.now_ns()
                if self._t0_mono is None or now < self._t0_mono - lead:
                    self._publish()  # the start poses, until the grid begins
                    deadline = now + self.period_ns
                    if self._t0_mono is not None:
                        deadline = min(deadline, self._t0_mono - lead)
                else:
                    k = max(0, (self.wall.now_ns() - self._t0_mono + lead) // self.period_ns)
                    while self.step < k:  # a starved world catches up, step by step
                        self._step()
                    if k == 0 and self.step == 0:
                        self._publish()
                    deadline = self._t0_mono + (k + 1) * self.period_ns - lead
                self.wall.sleep_until(deadline)
        except KeyboardInterrupt:
            self.request_stop(Ending(End.OPERATOR, "interrupted"))
        return self._stop

    def _step(self) -> None:
        now = self.wall.now_ns()
        events = []
        with self._lock:
            for rid, link in self.links.items():
                v, w, tick = self._cmd[rid]
                last = self._last_cmd[rid]
                if last is not None and now - last > self.watchdog_ns and not self._watchdog_tripped[rid]:
                    self._watchdog_tripped[rid] = True
                    self.watchdog_stops.append(rid)
                    events.append(rid)
                if self._stopped or self._watchdog_tripped[rid]:
                    v = w = 0.0
                elif 0 <= tick < self.step:
                    self.late_commands += 1  # the command for this period came too late: the older one holds
                link.send(v, w)
            self.sim.advance(self.period_ns)
            self.step += 1
        for rid in events:
            log.warning("watchdog", robot=rid)
            reason = f"world watchdog: no command for {self.watchdog_ns * 1e-9:g} s, robot stopped"
            from fleetctl.agents.links import event_payload as _event_payload

            self._events.put(_event_payload(Event(self.step * self.period_ns * 1e-9, Hold.LINK_LOST, reason, (rid,),
                                                  "error", cause=Hold.LINK_LOST, data={"by": "world"})))
        self._publish()

    def _publish(self) -> None:
        with self._lock:
            frame = self.source.latest()
        # The frame number is the grid tick (−1 before the start): the recorder takes the
        # robots' true poses of tick k from it.
        step = self.step if self._t0_mono is not None else -1
        self.poses.publish(replace(frame, frame_number=step), self.sim.now_ns())
