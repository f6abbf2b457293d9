"""The simulated robots of a distributed dry run, and the pose publisher of a lab run.

``World`` runs the fleet's simulated adapters (the ``sim`` pose source and links, found
through the registry like any adapter) behind Zenoh: commands in, one pose frame of the
whole fleet out on ``<prefix>/poses``. Each tick's command is the (v, w) of the agent's one
message, ``<prefix>/agent/<id>`` (so an agent puts one message a tick, not two); an
agent's stop when it ends comes on ``<prefix>/cmd_vel/<id>``. A payload that is not a
command of a robot of the fleet is counted (``rejected``) and ignored.

Two ways to keep time:

- **lock-step** (``run --dry-run --agents``): the world publishes the frame of tick k,
  waits until every live agent has answered tick k, then moves the robots one period on
  its simulated clock. Nothing depends on the host's speed, so the run equals the central
  dry run.
- **real time** (``--realtime``, rehearsals): the world steps on the agents' wall-clock
  grid with each robot's newest command. A command older than ``COMMAND_TIMEOUT_TICKS``
  periods is not used: the robot stops, as a real robot's driver stops it, and resumes
  with the next fresh command. Like an AmigoBot's own watchdog, a robot whose commands
  stop for ``telemetry.watchdog_s`` is stopped for good (``link_lost``, ``by: world``).

``PosePublisher`` turns one pose frame into the fleet's frame message; ``fleetctl poses``
uses it on the lab's NatNet source.
"""

from __future__ import annotations

import math
import threading
import time

import structlog
import zenoh

from fleetctl.agents.links import event_payload, wall_to_mono_ns
from fleetctl.agents.net import publisher
import numpy as np

from fleetctl.agents.wire import FrameMsg, Keys, decode_cmd_vel, decode_command, loads
from fleetctl.config import Fleet
from fleetctl.reasons import End, Ending, Hold
from fleetctl.session.adapters import open_adapters
from fleetctl.clock import MonotonicClock, SimClock
from fleetctl.records import Event
from fleetctl.sinks.telemetry import fleet_prefix
from fleetctl.types import PoseFrame

log = structlog.get_logger(__name__)

#: The real-time world publishes poses this long before each tick of the grid, so agents use a fresh one, s.
POSE_LEAD_S = 0.003
#: A command older than this many periods stops its robot (a real-time world).
COMMAND_TIMEOUT_TICKS = 3
#: A robot's stops are logged at most this often (each is an event in the record), ns.
LOG_EVERY_NS = 1_000_000_000
#: The pose of a body the frame does not have.
_UNKNOWN = (math.nan, math.nan, math.nan)


class PosePublisher:
    """Publishes a frame as one ``<prefix>/poses`` message, robots in fleet-file order."""

    def __init__(self, fleet: Fleet, session, keys: Keys, lossless: bool = False):
        self.ids = [r.id for r in fleet.robots]
        self.bodies = [r.body_key for r in fleet.robots]
        self._pub = publisher(session, keys.poses, lossless)
        self.published = 0

    def publish(self, frame: PoseFrame, now_ns: int, number: int | None = None) -> None:
        """``number``: the frame's number on the wire (default: the source's)."""
        got = [frame.bodies.get(body) for body in self.bodies]
        pose = np.array([_UNKNOWN if b is None else (b.x, b.y, b.theta) for b in got], dtype=float)
        valid = np.array([b is not None and b.valid for b in got], dtype=bool)
        number = frame.frame_number if number is None else number
        self._pub.put(FrameMsg(number, (now_ns - frame.capture_ns) * 1e-9, time.time_ns(), pose, valid).encode())
        self.published += 1

    def close(self) -> None:
        self._pub.undeclare()


class World:
    """Simulated robots over Zenoh at ``fleet.rate_hz``; ``run`` until ``stop``.

    lockstep: step when every live agent has answered (simulated time), else on the
    wall-clock grid."""

    def __init__(self, fleet: Fleet, session, watchdog_s: float | None = None, lockstep: bool = False):
        self.fleet, self.session, self.lockstep = fleet, session, lockstep
        self.keys = Keys(fleet_prefix(fleet.telemetry, fleet.name))
        self.wall = MonotonicClock()
        self.sim = SimClock()  # the robots' time, stepped one period at a time
        self.source, self.links, _, _ = open_adapters(fleet, self.sim, dry_run=True)
        self.watchdog_ns = round((watchdog_s or fleet.telemetry.watchdog_s) * 1e9)
        self.period_ns = round(1e9 / fleet.rate_hz)
        self._cv = threading.Condition()
        self._cmd = {rid: (0.0, 0.0, -1) for rid in self.links}  # newest (v, w, tick) received
        self._last_cmd = {rid: None for rid in self.links}  # wall ns of its arrival
        self._watchdog_tripped = {rid: False for rid in self.links}
        self._timed_out = {rid: False for rid in self.links}
        self._agents: set[str] = set()  # robots whose agent is up (liveliness)
        self._logged_ns: dict[str, int] = {}
        self._stopped = False
        self._t0_mono: int | None = None
        self._stop: Ending | None = None
        self.step = 0  # the tick whose poses were published last
        self.watchdog_stops: list[str] = []
        self.commands = 0
        self.late_commands = 0
        self.rejected = 0  # payloads that were not a command of a robot of the fleet
        self._file_ids = [r.id for r in fleet.robots]  # robots on the wire: their index in the fleet file

    def open(self) -> None:
        self.source.start()
        for link in self.links.values():
            link.connect()
        self.poses = PosePublisher(self.fleet, self.session, self.keys, lossless=True)  # the record's truth
        self._events = publisher(self.session, self.keys.events, lossless=True)
        self._subs = [
            self.session.declare_subscriber(self.keys.all_agents, self._on_message),
            self.session.declare_subscriber(self.keys.all_cmd_vel, self._on_cmd),
            self.session.declare_subscriber(self.keys.start, self._on_start),
            self.session.declare_subscriber(self.keys.stop, self._on_stop),
            self.session.liveliness().declare_subscriber(self.keys.alive_agents, self._on_agent, history=True),
        ]
        self._token = self.session.liveliness().declare_token(self.keys.alive_token("world", self.fleet.name))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._token.undeclare()
        with self._cv:
            for link in self.links.values():
                link.close()
            self.source.close()
        self.poses.close()
        self._events.undeclare()
        if self.rejected:
            log.warning("payloads ignored: not a command of a robot of the fleet", count=self.rejected)

    def request_stop(self, ending: Ending) -> None:
        with self._cv:
            if self._stop is None:
                self._stop = ending
            self._cv.notify_all()
        self.wall.interrupt()

    # Zenoh's threads.
    def _on_message(self, sample) -> None:
        """An agent's message of tick k: its row's (v, w) is the robot's command of tick k
        (tick −1, an announcement before the start, commands nothing)."""
        rid = self.keys.robot_of(sample.key_expr)
        got = decode_command(sample.payload.to_bytes(), len(self._file_ids))
        if got is None or rid not in self.links or self._file_ids[got[0]] != rid:
            self._reject()
            return
        _, tick, v, w = got
        if tick >= 0:
            self._command(rid, v, w, tick)

    def _on_cmd(self, sample) -> None:
        """An agent's stop as it ends (its link's stop): zero, for its last tick."""
        rid = self.keys.robot_of(sample.key_expr)
        got = decode_cmd_vel(sample.payload.to_bytes())
        if rid not in self.links or got is None:
            self._reject()
            return
        v, w, tick, _ = got
        self._command(rid, v, w, tick)

    def _reject(self) -> None:
        with self._cv:
            self.rejected += 1

    def _command(self, rid: str, v: float, w: float, tick: int) -> None:
        if not (math.isfinite(v) and math.isfinite(w)):
            v = w = 0.0
        with self._cv:
            if tick >= self._cmd[rid][2]:
                self._cmd[rid] = (v, w, tick)
            self._last_cmd[rid] = self.wall.now_ns()
            self._watchdog_tripped[rid] = False
            self.commands += 1
            self._cv.notify_all()

    def _on_agent(self, sample) -> None:
        rid = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._cv:
            (self._agents.add if sample.kind == zenoh.SampleKind.PUT else self._agents.discard)(rid)
            self._cv.notify_all()

    def _on_start(self, sample) -> None:
        o = loads(sample.payload.to_bytes()) or {}
        if isinstance(o.get("t0_ns"), int) and self._t0_mono is None:
            with self._cv:
                self._t0_mono = wall_to_mono_ns(o["t0_ns"])
                self._cv.notify_all()
            self.wall.interrupt()

    def _on_stop(self, _sample) -> None:
        # The robots' own stop, whatever the agents do: from the next step on, no robot moves.
        with self._cv:
            self._stopped = True
            if self.lockstep:  # nobody answers a stopped run: the world ends too
                self._stop = self._stop or Ending(End.OPERATOR, "stop")
            self._cv.notify_all()

    # Running.
    def run(self) -> Ending:
        """Publish the start poses each period until the start, then step (lock-step or on
        the grid) until stopped."""
        try:
            self._until_start()
            if self._stop is None:
                (self._run_lockstep if self.lockstep else self._run_grid)()
        except KeyboardInterrupt:
            self.request_stop(Ending(End.OPERATOR, "interrupted"))
        return self._stop

    def _until_start(self) -> None:
        """The start poses (frame −1) each period, so every agent announces where it is."""
        lead = 0 if self.lockstep else round(POSE_LEAD_S * 1e9)
        while self._stop is None:
            now = self.wall.now_ns()
            if self._t0_mono is not None and (self.lockstep or now >= self._t0_mono - lead):
                return
            self._publish(-1)
            deadline = now + self.period_ns
            if self._t0_mono is not None:
                deadline = min(deadline, self._t0_mono - lead)
            self.wall.sleep_until(deadline)

    def _run_lockstep(self) -> None:
        """Tick k's poses out; once every live agent's command of tick k is in, move one period."""
        self._publish(0)
        while True:
            with self._cv:
                self._cv.wait_for(self._answered)
                if self._stop is None and not self._agents:  # every agent has ended
                    self._stop = Ending(End.DURATION)
                if self._stop is not None:
                    return
            self._step()

    def _answered(self) -> bool:
        return self._stop is not None or all(self._cmd[rid][2] >= self.step for rid in self._agents
                                             if rid in self._cmd)

    def _run_grid(self) -> None:
        """At t0 + k·period − POSE_LEAD_S the robots move from t_{k−1} to t_k with the
        commands of tick k − 1 (the newest received) and the poses of t_k go out."""
        lead = round(POSE_LEAD_S * 1e9)
        self._publish(0)
        while self._stop is None:
            if not self._agents and self.step > 0:  # every agent has ended
                self._stop = Ending(End.DURATION)
                return
            k = max(0, (self.wall.now_ns() - self._t0_mono + lead) // self.period_ns)
            while self.step < k and self._stop is None:  # a starved world catches up, step by step
                self._step()
            self.wall.sleep_until(self._t0_mono + (k + 1) * self.period_ns - lead)

    def _step(self) -> None:
        """Move every robot one period with its command for the tick just published, then
        publish the next tick's poses."""
        now = self.wall.now_ns()
        events = []
        with self._cv:
            for rid, link in self.links.items():
                v, w, tick = self._cmd[rid]
                last = self._last_cmd[rid]
                if last is not None and now - last > self.watchdog_ns and not self._watchdog_tripped[rid]:
                    self._watchdog_tripped[rid] = True
                    self.watchdog_stops.append(rid)
                    events.append((rid, f"world watchdog: no command for {self.watchdog_ns * 1e-9:g} s, robot stopped"))
                timed_out = tick < self.step - COMMAND_TIMEOUT_TICKS
                if timed_out and not self._timed_out[rid] and tick >= 0:
                    events.append((rid, f"command timeout: newest command {self.step - tick} periods old, robot stopped"))
                self._timed_out[rid] = timed_out
                if self._stopped or self._watchdog_tripped[rid] or timed_out:
                    v = w = 0.0
                elif 0 <= tick < self.step:
                    self.late_commands += 1  # the command for this period came late: the older one holds
                link.send(v, w)
            self.sim.advance(self.period_ns)
            self.step += 1
        for rid, reason in events:
            if now - self._logged_ns.get(rid, -LOG_EVERY_NS) >= LOG_EVERY_NS:  # every stop is recorded, a few said
                self._logged_ns[rid] = now
                log.warning("robot stopped by the world", robot=rid, reason=reason)
            self._events.put(event_payload(Event(self.step * self.period_ns * 1e-9, Hold.LINK_LOST, reason, (rid,),
                                                 "error", cause=Hold.LINK_LOST, data={"by": "world"})))
        self._publish(self.step)

    def _publish(self, number: int) -> None:
        """The frame of tick ``number`` (−1 before the start): the recorder takes the robots'
        true poses of tick k from it."""
        with self._cv:
            frame = self.source.latest()
        self.poses.publish(frame, self.sim.now_ns(), number)
