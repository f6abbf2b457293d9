"""One robot's agent: its row of the law, its own safety gate and its own link.

Each tick (k, due at t0 + k·period + its stage's offset on the agreed time grid):

    own pose (pose topic or the pose source itself) ─┐
    neighbours' newest broadcasts (graph only) ──────┼─▶ ContainmentLaw.step(rows=[i])
    front points sensed within d + w ────────────────┘        │
        → (v, w) within limits → SafetyGate (own robot) → own link → broadcast + tick row

The agent knows nothing else about the fleet: the other rows of the law's input are NaN.
Stages run in the central loop's order (main leader, secondary leaders, followers), each
``STAGE_OFFSET`` of a period after the previous one, so that on a quiet network a stage
hears the earlier stage's broadcast of the same tick, as the central loop computes it.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
import structlog

from fleetctl.agents.links import (Faults, WorldLink, delay_summary, event_payload, inf_or, link_row, listens_to,
                                   stage_of, wall_to_mono_ns)
from fleetctl.agents.wire import BroadcastMsg, Keys, PoseMsg, tick_payload
from fleetctl.config import Fleet
from fleetctl.control.kinematics import front_point, unicycle_command
from fleetctl.control.law import Broadcast, ContainmentLaw
from fleetctl.errors import ConfigError, FleetError
from fleetctl.reasons import End, Ending, EventKind, Hold
from fleetctl.session.adapters import ESTOP
from fleetctl.session.clock import MonotonicClock
from fleetctl.session.gate import GateInput, SafetyGate
from fleetctl.sinks.base import Event
from fleetctl.sinks.telemetry import CommandPlane, fleet_prefix
from fleetctl.types import RobotStatus

log = structlog.get_logger(__name__)

#: A stage's tick runs this fraction of a period after the previous stage's (1.5 ms at 100 Hz).
STAGE_OFFSET = 0.15
#: A healthy stand-in for the rows of robots this agent does not drive.
_OTHER = RobotStatus(connected=True, link_age_s=0.0, motors_enabled=True)


@dataclass
class _Hearing:
    """How this tick's broadcasts were heard: age (s) and lag (ticks) per neighbour, and the
    neighbours not heard in time."""

    age_s: dict[str, float] = field(default_factory=dict)
    lag_ticks: dict[str, int] = field(default_factory=dict)
    stale: list[str] = field(default_factory=list)


class _Inbox:
    """What arrives on Zenoh's threads, newest only, stamped on arrival (monotonic ns)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.pose: PoseMsg | None = None
        self.pose_rx_ns = 0
        self.heard: dict[str, tuple[BroadcastMsg, int]] = {}
        self.start_wall_ns: int | None = None
        self.started = threading.Event()


class Agent:
    """Robot ``robot_id``'s law, gate and link.

    session: an open Zenoh session; link: its robot's link (None: ``WorldLink``, a dry run);
    source: a pose source that sees every body (None: the pose topic).
    """

    def __init__(self, fleet: Fleet, robot_id: str, session, *, link=None, source=None,
                 faults: Faults = Faults(), clock=None):
        if fleet.followers == "exact":
            raise ConfigError([("followers: exact couples every follower in one computation; "
                                "an agent computes one robot (use followers: decentralized)")])
        self.fleet, self.session = fleet, session
        self.law = ContainmentLaw(fleet.law_spec())
        self.ids = tuple(self.law.graph.ids)
        if robot_id not in self.ids:
            raise ConfigError([f"robot {robot_id!r} is not in the fleet (robots: {', '.join(self.ids)})"])
        self.robot_id, self.i = robot_id, self.ids.index(robot_id)
        n = len(self.ids)
        robots = [fleet.robot(r) for r in self.ids]
        self.l = np.array([fleet.limit(r, "l") for r in robots])
        self.v_max = np.array([inf_or(fleet.limit(r, "v_max")) for r in robots])
        self.w_max = np.array([inf_or(fleet.limit(r, "w_max")) for r in robots])
        self.bodies = [r.body_key for r in robots]
        self.radius = fleet.avoidance.d + fleet.avoidance.width
        self.period_ns = round(1e9 / fleet.rate_hz)
        self.offset_ns = round(stage_of(self.law, self.i) * STAGE_OFFSET * self.period_ns)
        self.neighbours = listens_to(self.law, self.i)
        self.keys = Keys(fleet_prefix(fleet.telemetry, fleet.name))
        self.clock = clock or MonotonicClock()
        self.gate = SafetyGate(fleet, self.ids, self.l)
        self.faults = faults
        self._rng = random.Random(faults.seed)
        self._outbox: deque[tuple[int, bytes]] = deque()
        self.delays: deque[float] = deque(maxlen=100_000)  # neighbours' broadcasts: publish to arrival, s
        self.inbox = _Inbox()
        self.link = link or WorldLink(robot_id, session, self.keys)
        self.source = source
        self._stop: Ending | None = None
        self.ticks = 0
        self.sent = self.dropped = self.skipped = 0
        self._n = n
        self._w = 0.0
        self._token = None
        self._subs: list = []
        self._plane: CommandPlane | None = None
        self._t0_mono: int | None = None
        self._pub_bc = session.declare_publisher(self.keys.broadcast(robot_id))
        self._pub_tick = session.declare_publisher(self.keys.tick(robot_id))
        self._pub_events = session.declare_publisher(self.keys.events)

    # ------------------------------------------------------------------ wiring

    def open(self) -> None:
        """Subscribe, connect the link, then announce readiness (``<prefix>/alive/agent/<id>``)."""
        s, k = self.session, self.keys
        if self.source is None:
            self._subs.append(s.declare_subscriber(k.pose(self.robot_id), self._on_pose))
        else:
            self.source.start()
        for j in self.neighbours:
            self._subs.append(s.declare_subscriber(k.broadcast(self.ids[j]), self._on_broadcast))
        self._subs.append(s.declare_subscriber(k.start, self._on_start))
        self._plane = CommandPlane(s, k.prefix, self.ids, self._t, self.request_stop,
                                   self.gate.confirm_resume, self._emit)
        self.link.connect()
        self._token = s.liveliness().declare_token(k.alive_token("agent", self.robot_id))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        if self._plane:
            self._plane.close()
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for pub in (self._pub_bc, self._pub_tick, self._pub_events):
            pub.undeclare()
        if self.source is not None:
            self.source.close()

    def _on_pose(self, sample) -> None:
        msg = PoseMsg.decode(sample.payload.to_bytes())
        if msg is not None:
            with self.inbox.lock:
                self.inbox.pose, self.inbox.pose_rx_ns = msg, self.clock.now_ns()

    def _on_broadcast(self, sample) -> None:
        msg = BroadcastMsg.decode(sample.payload.to_bytes())
        if msg is not None:
            self.delays.append((time.time_ns() - msg.stamp_ns) * 1e-9)  # publish to arrival (wall clocks)
            with self.inbox.lock:
                old = self.inbox.heard.get(msg.robot)
                if old is None or msg.tick >= old[0].tick:
                    self.inbox.heard[msg.robot] = (msg, self.clock.now_ns())

    def _on_start(self, sample) -> None:
        from fleetctl.agents.wire import loads

        o = loads(sample.payload.to_bytes()) or {}
        if isinstance(o.get("t0_ns"), int) and self.inbox.start_wall_ns is None:
            self.inbox.start_wall_ns = o["t0_ns"]
            self.inbox.started.set()
            self.clock.interrupt()

    def request_stop(self, ending: Ending) -> None:
        """Stop at the next tick (any thread, a signal handler)."""
        if self._stop is None:
            self._stop = ending
        self.inbox.started.set()
        self.clock.interrupt()

    # ------------------------------------------------------------------ running

    def run(self, duration_s: float | None, start_wall_ns: int | None = None,
            wait_start_s: float | None = None) -> Ending:
        """Wait for the start (``start_wall_ns``, else a ``<prefix>/start``), run until
        ``duration_s`` of law time or a stop; the robot is stopped whatever ends it."""
        ending = Ending(End.DURATION)
        try:
            if start_wall_ns is None:
                give_up = None if wait_start_s is None else time.monotonic() + wait_start_s
                while not self.inbox.started.wait(self.period_ns * 1e-9):
                    self._announce()  # so that at tick 0 every listener knows where this robot is
                    if give_up is not None and time.monotonic() > give_up:
                        ending = Ending(End.ERROR, "no start received")
                        return ending
                start_wall_ns = self.inbox.start_wall_ns
            if self._stop is not None:
                return self._stop
            self._t0_mono = wall_to_mono_ns(start_wall_ns)
            last = None if duration_s is None else round(duration_s * self.fleet.rate_hz)
            k = max(0, math.ceil((self.clock.now_ns() - self._t0_mono - self.offset_ns) / self.period_ns))
            while last is None or k <= last:
                deadline = self._t0_mono + k * self.period_ns + self.offset_ns
                self.clock.sleep_until(deadline)
                if self._stop is not None:
                    ending = self._stop
                    break
                now = self.clock.now_ns()
                if now < deadline:
                    continue  # woken early by a start or a stop that was not for us
                behind = (now - deadline) // self.period_ns
                if behind:  # a starved process skips to the newest due tick: the grid is shared
                    self.skipped += behind
                    k += behind
                    deadline += behind * self.period_ns
                    if last is not None and k > last:
                        break
                self._tick(k, deadline)
                k += 1
        except KeyboardInterrupt:
            ending = Ending(End.OPERATOR, "interrupted")
        except BaseException as exc:
            ending = Ending(End.ERROR, f"{type(exc).__name__}: {exc}")
            raise
        finally:
            self._finish(ending)
        return ending

    def _announce(self) -> None:
        """Before the start: the robot's front point and heading, nothing fed forward (tick −1)."""
        pose, valid, _, _ = self._own_pose(self.clock.now_ns())
        if valid:
            z = front_point(pose[0], pose[1], pose[2], self.l[self.i])
            self._pub_bc.put(BroadcastMsg(self.robot_id, -1, 0.0, time.time_ns(), tuple(map(float, z)), (0.0, 0.0),
                                          float(pose[2]), 0.0, True).encode())

    def _finish(self, ending: Ending) -> None:
        for what, action in (("stop", self.link.stop), ("close", self.link.close)):
            try:
                action()
            except Exception as exc:  # the robot's stop is tried even if a step failed
                log.warning(f"{what} failed", robot=self.robot_id, error=str(exc))
        level = "info" if ending.end in (End.DURATION, End.OPERATOR) else "error"
        self._emit(Event(self._t(), EventKind.STOP, str(ending), (self.robot_id,), level, cause=ending.end,
                         data={"by": f"agent/{self.robot_id}", "ticks": self.ticks, "skipped": self.skipped,
                               "broadcasts_sent": self.sent, "broadcasts_dropped": self.dropped,
                               **delay_summary(self.delays)}))

    def _t(self) -> float:
        return 0.0 if self._t0_mono is None else (self.clock.now_ns() - self._t0_mono) * 1e-9

    def _emit(self, event: Event) -> None:
        self._pub_events.put(event_payload(event))

    # ------------------------------------------------------------------ one tick

    def _own_pose(self, now_ns: int) -> tuple[np.ndarray, bool, float, np.ndarray]:
        """(x, y, θ), fresh, age s, sensed front points (n×2, NaN: not sensed)."""
        i, n = self.i, self._n
        sensed = np.full((n, 2), np.nan)
        if self.source is not None:
            frame = self.source.latest()
            bodies = [frame.bodies.get(b) for b in self.bodies]
            ok = np.array([b is not None and b.valid for b in bodies])
            pose = np.array([(b.x, b.y, b.theta) if b is not None else (np.nan,) * 3 for b in bodies])
            z = front_point(pose[:, 0], pose[:, 1], pose[:, 2], self.l)
            near = ok & (np.hypot(*(z - z[i]).T) < self.radius)
            sensed[near] = z[near]
            age = (now_ns - frame.capture_ns) * 1e-9
            return pose[i], bool(ok[i]), age, sensed
        with self.inbox.lock:
            msg, rx = self.inbox.pose, self.inbox.pose_rx_ns
        if msg is None:
            return np.zeros(3), False, math.inf, sensed
        age = msg.age_s + (now_ns - rx) * 1e-9
        for rid, zz in msg.sensed.items():
            if rid in self.ids:
                sensed[self.ids.index(rid)] = zz
        return np.array([msg.x, msg.y, msg.theta]), msg.valid, age, sensed

    def _tick(self, k: int, deadline_ns: int) -> None:
        start = self.clock.now_ns()
        work = time.perf_counter_ns()
        i = self.i
        t = k * self.period_ns * 1e-9
        lateness = (start - deadline_ns) * 1e-9
        pose, valid, age, sensed = self._own_pose(start)
        fresh = valid and age <= self.fleet.safety.pose_timeout_s
        zi = front_point(pose[0], pose[1], pose[2], self.l[i])
        sensed[i] = zi
        heard, hearing = self._hear(k, start, zi, pose[2])
        out, sent = self.law.step(t, heard, sensed, rows=[i])
        u = out.u[[i]]
        if not np.isfinite(u).all():
            u = np.zeros_like(u)  # a neighbour never heard: held below, and no NaN reaches the link
        v, w, _, saturated = unicycle_command(u, pose[[2]], self.l[[i]], self.v_max[[i]], self.w_max[[i]])
        status = self.link.status()
        decision = self._decide(t, sensed, pose[2], (v[0], w[0]), fresh, status, lateness, not hearing.stale)
        stopped = bool(decision.stopped[i])
        command = (0.0, 0.0) if stopped else (float(v[0]), float(w[0]))
        failed = self._send(k, decision, command)
        self._report(decision, hearing.stale)
        nu = (0.0, 0.0) if stopped else tuple(map(float, sent.nu[i]))
        self._publish(k, BroadcastMsg(self.robot_id, k, t, time.time_ns(), tuple(map(float, zi)), nu,
                                      float(pose[2]), command[1], stopped).encode(), start)
        row = {
            "tick": k, "t": t, "stamp_ns": time.time_ns(), "pose": pose.tolist(), "pose_valid": bool(fresh),
            "pose_age_s": float(age), "front": zi.tolist(), "target": out.target[i].tolist(),
            "nominal": out.nominal[i].tolist(), "repulsive": out.repulsive[i].tolist(), "u": u[0].tolist(),
            "v": command[0], "w": command[1], "saturated": bool(saturated[0]) and not stopped, "stopped": stopped,
            "holds": self._holds(), "lateness_s": lateness, "compute_s": (time.perf_counter_ns() - work) * 1e-9,
            "ref": [*map(float, out.reference.p), *map(float, out.reference.v)],
            "heard_age_s": hearing.age_s, "heard_lag_ticks": hearing.lag_ticks, "send_failed": failed,
            "link": link_row(status),
        }
        self._pub_tick.put(tick_payload(self.robot_id, row))
        self.ticks += 1

    def _hear(self, k: int, now_ns: int, zi: np.ndarray, theta_i: float) -> tuple[Broadcast, _Hearing]:
        """The law's input: this robot's own row, its neighbours' newest broadcasts (NaN for
        the rest of the fleet), and how old and how many ticks behind each one is."""
        i, n = self.i, self._n
        heard = Broadcast(np.full((n, 2), np.nan), np.zeros((n, 2)), np.full(n, np.nan), np.zeros(n))
        heard.z[i], heard.theta[i] = zi, theta_i
        hearing = _Hearing()
        with self.inbox.lock:
            got = {j: self.inbox.heard.get(self.ids[j]) for j in self.neighbours}
        for j, entry in got.items():
            rid = self.ids[j]
            if entry is None:
                hearing.stale.append(rid)
                continue
            msg, rx = entry
            heard.z[j], heard.nu[j], heard.theta[j], heard.w[j] = msg.z, msg.nu, msg.theta, msg.w
            hearing.age_s[rid] = (now_ns - rx) * 1e-9
            hearing.lag_ticks[rid] = k - msg.tick
            if hearing.age_s[rid] > self.fleet.telemetry.neighbour_timeout_s or not np.isfinite(msg.z).all():
                hearing.stale.append(rid)
        return heard, hearing

    def _decide(self, t: float, sensed: np.ndarray, theta_i: float, command: tuple[float, float], fresh: bool,
                status: RobotStatus, lateness: float, heard_fresh: bool):
        """The gate on this robot's row alone (the others' rows stand in as healthy and still)."""
        i, n = self.i, self._n
        v, w, theta = np.zeros(n), np.zeros(n), np.zeros(n)
        v[i], w[i], theta[i] = command[0], command[1], theta_i
        fresh_all, heard_all = np.ones(n, dtype=bool), np.ones(n, dtype=bool)
        fresh_all[i], heard_all[i] = fresh, heard_fresh
        statuses = [_OTHER] * n
        statuses[i] = status
        return self.gate.check(GateInput(t, sensed, theta, v, w, fresh_all, statuses, np.zeros(n, dtype=bool),
                                         lateness, None, heard_all))

    def _send(self, k: int, decision, command: tuple[float, float]) -> bool:
        """Command the robot (an e-stop first if the gate says so); whether the link failed."""
        if isinstance(self.link, WorldLink):
            self.link.tick = k
        try:
            if self.i in decision.estop and ESTOP in self.link.capabilities:
                self.link.estop()
            self.link.send(*command)
            return False
        except FleetError as exc:
            log.warning("send failed", robot=self.robot_id, error=str(exc))
            return True

    def _report(self, decision, stale: list[str]) -> None:
        """This robot's events (a stale neighbour named), and a policy's end of the run."""
        for event in decision.events:
            if self.robot_id in event.robots:
                if event.kind is Hold.STALE_NEIGHBOUR:
                    event = replace(event, reason=f"{event.reason}: {', '.join(stale)}")
                self._emit(replace(event, robots=(self.robot_id,)))
        if decision.ending:
            self.request_stop(decision.ending)

    def _holds(self) -> list[str]:
        return sorted(h.value for h in self.gate.reasons(self.robot_id)) + sorted(h.value for h in self.gate.holds)

    def _publish(self, k: int, payload: bytes, now_ns: int) -> None:
        """Publish this tick's broadcast, through the injected delay and loss."""
        f = self.faults
        if f.loss and self._rng.random() < f.loss:
            self.dropped += 1
        else:
            self._outbox.append((now_ns + round(f.delay_s * 1e9), payload))
        while self._outbox and self._outbox[0][0] <= now_ns + self.period_ns // 2:
            self._pub_bc.put(self._outbox.popleft()[1])
            self.sent += 1
