"""One robot's agent: its row of the law, its own safety gate and its own link.

Each tick k:

    own pose, neighbours' positions, front points within d + w  (one pose frame) ─┐
    neighbours' broadcasts (graph only): fed-forward velocity ν, turn rate w ─────┼─▶ ContainmentLaw.step(rows=[i])
        → (v, w) within limits → SafetyGate (own robot) → own link → one message: broadcast and row

The agent knows nothing else about the fleet: the other rows of the law's input are NaN.
What each tick hears is the central loop's rule (``agents/hearing.py``).

- **Lock-step** (``lockstep=True``, a distributed dry run): tick k runs once the world's
  frame of tick k and every broadcast that rule names have arrived (a neighbour whose
  agent is gone is not waited for: it is stale). Time is the tick's, so the run equals the
  central dry run bit for bit, however slow the host.
- **Real time**: tick k is due at t0 + k·period plus its stage's ``STAGE_OFFSET``, on the
  grid every agent shares, with the newest broadcasts. A tick that starts later than
  ``safety.overrun_s`` holds the robot at once (``overrun``); a pose frame older than the
  time in which the fastest robot can move ``position_error_m`` (its front point's speed
  bound, ``Fleet.speed_bounds``) holds it as a stale pose; a
  neighbour's broadcast older than ``telemetry.neighbour_timeout_s`` holds it with
  ``stale_neighbour``.

The tick's computation (law, (v, w), gate, and what a held robot broadcasts: ν = 0) is the
central loop's own, ``session/tick.py`` with ``rows=[i]``; as there, a send that fails holds
the robot from the next tick (``link_lost``).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import replace

import numpy as np
import structlog
import zenoh

from fleetctl.agents.hearing import HearingRule
from fleetctl.agents.inbox import Inbox
from fleetctl.agents.links import (Faults, FaultyPublisher, WorldLink, delay_summary, event_payload, position_error_m,
                                   stage_of, wall_to_mono_ns)
from fleetctl.agents.net import publisher
from fleetctl.agents.message import Seen, TickMessage
from fleetctl.agents.wire import STOPPED, BroadcastMsg, FrameMsg, Keys, agent_payload, loads
from fleetctl.config import Fleet
from fleetctl.control.kinematics import front_point
from fleetctl.errors import ConfigError, FleetError
from fleetctl.reasons import End, Ending, EventKind, Hold
from fleetctl.clock import MonotonicClock
from fleetctl.interfaces import ESTOP
from fleetctl.records import Event
from fleetctl.session.commands import CommandPort
from fleetctl.session.gate import Decision, SafetyGate
from fleetctl.session.tick import LimitArrays, Rows, TickInput, TickOutput, run_tick
from fleetctl.sinks.telemetry import CommandPlane, fleet_prefix

log = structlog.get_logger(__name__)

#: The row of a message that is not a tick's (the announcement before the start).
_UNKNOWN_ROW = (math.nan,) * 24
#: One row's flag, False or True (read-only: every tick hands the same two to its gate).
_ONE = (np.zeros(1, dtype=bool), np.ones(1, dtype=bool))
for _flag in _ONE:
    _flag.flags.writeable = False
#: A stage's tick runs this fraction of a period after the previous stage's (1.5 ms at 100 Hz), real time.
STAGE_OFFSET = 0.15

class Agent:
    """Robot ``robot_id``'s law, gate and link.

    session: an open Zenoh session; link: its robot's link (None: ``WorldLink``, a dry run);
    source: a pose source that sees every body (None: the world's or ``fleetctl poses``'
    frames); lockstep: tick when the inputs of the tick are in, on the tick's own time.
    """

    def __init__(self, fleet: Fleet, robot_id: str, session, *, link=None, source=None,
                 faults: Faults = Faults(), clock=None, lockstep: bool = False):
        if fleet.followers == "exact":
            raise ConfigError([("followers: exact couples every follower in one computation; "
                                "an agent computes one robot (use followers: decentralized)")])
        self.fleet, self.session, self.lockstep = fleet, session, lockstep
        self.law = fleet.build_law()
        self.ids = tuple(self.law.ids)
        if robot_id not in self.ids:
            raise ConfigError([f"robot {robot_id!r} is not in the fleet (robots: {', '.join(self.ids)})"])
        self.robot_id, self.i = robot_id, self.ids.index(robot_id)
        n = len(self.ids)
        # the binary wire names robots by their index in the fleet file
        self.file_ids = tuple(r.id for r in fleet.robots)
        self.wire_index = self.file_ids.index(robot_id)
        self._from_file = np.array([self.file_ids.index(rid) for rid in self.ids])
        if self.ids == self.file_ids:  # the law's order is the file's: a frame is read as it is
            self._from_file = None
        self._message = TickMessage(robot_id, self.i, self.wire_index,
                                    {rid: self.file_ids.index(rid) for rid in self.ids})
        self.limits = LimitArrays.of(fleet, self.ids)
        self._rows = Rows([self.i], n, self.limits)  # this robot's row, and the others' stand-ins for its gate
        self.bodies = [fleet.robot(r).body_key for r in self.ids]
        self.radius = fleet.avoidance.d + fleet.avoidance.width
        self.period_ns = round(1e9 / fleet.rate_hz)
        self.stage = stage_of(self.law, self.i)
        self.offset_ns = round(self.stage * STAGE_OFFSET * self.period_ns)
        self.hearing = HearingRule(self.law, self.i, self.period_ns, fleet.telemetry.neighbour_timeout_s, lockstep)
        self.neighbours = self.hearing.neighbours
        # real time: the oldest frame whose positions are still within position_error_m of
        # the truth (in lock-step a frame is its tick's, as in the central loop)
        self.max_frame_age_s = fleet.safety.pose_timeout_s
        if not lockstep:
            fastest = float(fleet.speed_bounds(self.ids)[1].max())
            self.max_frame_age_s = min(self.max_frame_age_s, position_error_m(fleet) / fastest)
        self.keys = Keys(fleet_prefix(fleet.telemetry, fleet.name))
        self.clock = clock or MonotonicClock()
        # an agent holds its robot at the first late tick, not after overrun_ticks of them
        once = fleet.model_copy(update={"safety": fleet.safety.model_copy(update={"overrun_ticks": 1})})
        self.gate = SafetyGate(once, self.ids, self.limits.l)
        self.delays: deque[float] = deque(maxlen=100_000)  # neighbours' broadcasts: publish to arrival, s
        self.inbox = Inbox(keep_frames=lockstep)
        self.link = link or WorldLink(robot_id, session, self.keys, lossless=lockstep)
        self.source = source
        self._stop: Ending | None = None
        self.ticks = 0
        self.skipped = 0
        self._n = n
        self._token = None
        self._subs: list = []
        self._plane: CommandPlane | None = None
        # the operator's commands for this robot, applied at the start of its next tick (as the
        # central loop does: never from Zenoh's thread into a gate at work), answered for it alone
        self.commands = CommandPort(self.ids, self.request_stop, drives=(robot_id,))
        self._t0_mono: int | None = None
        self._tick_t = 0.0  # the law time of the current tick (lock-step time)
        self._send_failed = False  # the last send raised: the gate holds the robot (link_lost)
        # one message a tick, its broadcast and its row: lossless, for it is the record
        self._pub = FaultyPublisher(publisher(session, self.keys.agent(robot_id), lossless=True), faults, self.period_ns)
        self._pub_events = publisher(session, self.keys.events, lossless=True)

    # ------------------------------------------------------------------ wiring

    def open(self) -> None:
        """Subscribe, connect the link, then announce readiness (``<prefix>/alive/agent/<id>``)."""
        s, k = self.session, self.keys
        if self.source is None:
            self._subs.append(s.declare_subscriber(k.poses, self._on_frame))
        else:
            self.source.start()
        for j in self.neighbours:
            self._subs.append(s.declare_subscriber(k.agent(self.ids[j]), self._on_broadcast))
        self._subs.append(s.liveliness().declare_subscriber(k.alive_agents, self._on_agent, history=True))
        self._subs.append(s.declare_subscriber(k.start, self._on_start))
        self._plane = CommandPlane(s, k.prefix, self.commands)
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
        for pub in (self._pub, self._pub_events):
            pub.undeclare()
        if self.source is not None:
            self.source.close()

    def _on_frame(self, sample) -> None:
        msg = FrameMsg.decode(sample.payload.to_bytes(), len(self.file_ids))
        if msg is not None:
            self.inbox.frame(msg, self.clock.now_ns())

    def _on_broadcast(self, sample) -> None:
        msg = BroadcastMsg.decode(sample.payload.to_bytes(), self.file_ids)
        if msg is not None:
            self.delays.append((time.time_ns() - msg.stamp_ns) * 1e-9)  # publish to arrival (wall clocks)
            self.inbox.broadcast(msg, self.clock.now_ns())

    def _on_agent(self, sample) -> None:
        self.inbox.agent(str(sample.key_expr).rsplit("/", 1)[-1], sample.kind == zenoh.SampleKind.PUT)

    def _on_start(self, sample) -> None:
        o = loads(sample.payload.to_bytes()) or {}
        if isinstance(o.get("t0_ns"), int):
            self.inbox.start(o["t0_ns"])
            self.clock.interrupt()

    def request_stop(self, ending: Ending) -> None:
        """Stop at the next tick (any thread, a signal handler): a policy's ending, or an
        operator's stop given to :attr:`commands`."""
        if self._stop is None:
            self._stop = ending
        self.inbox.wake()
        self.clock.interrupt()

    def _apply_commands(self) -> None:
        for event in self.commands.apply(self._t(), self.gate):
            self._emit(event)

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
            ending = (self._run_lockstep if self.lockstep else self._run_grid)(last) or ending
        except KeyboardInterrupt:
            ending = Ending(End.OPERATOR, "interrupted")
        except BaseException as exc:
            ending = Ending(End.ERROR, f"{type(exc).__name__}: {exc}")
            raise
        finally:
            self._finish(ending)
        return ending

    def _run_lockstep(self, last: int | None) -> Ending | None:
        """Tick k once its frame and the broadcasts it hears are in; its time is k periods."""
        k = 0
        while last is None or k <= last:
            with self.inbox.cv:
                self.inbox.cv.wait_for(lambda: self._stop is not None or self.hearing.ready(self.inbox, k))
            if self._stop is not None:
                return self._stop
            now = self._t0_mono + k * self.period_ns
            self._tick(k, now, now)
            k += 1
        # Leave once the world has every robot's last command, so every last broadcast was
        # put before it: a listener never takes this agent for gone while it waits for one.
        with self.inbox.cv:
            self.inbox.cv.wait_for(lambda: self._stop is not None or k in self.inbox.frames)
        return None

    def _run_grid(self, last: int | None) -> Ending | None:
        """Tick k at t0 + k·period + the stage's offset; a starved process skips to the
        newest due tick (the grid is shared) rather than run ticks back to back."""
        k = max(0, math.ceil((self.clock.now_ns() - self._t0_mono - self.offset_ns) / self.period_ns))
        while last is None or k <= last:
            deadline = self._t0_mono + k * self.period_ns + self.offset_ns
            self.clock.sleep_until(deadline)
            if self._stop is not None:
                return self._stop
            now = self.clock.now_ns()
            if now < deadline:
                continue  # woken early by a start or a stop that was not for us
            behind = (now - deadline) // self.period_ns
            if behind:
                self.skipped += behind
                k += behind
                deadline += behind * self.period_ns
                if last is not None and k > last:
                    break
            self._tick(k, deadline, now)
            k += 1
        return None

    def _announce(self) -> None:
        """Before the start: the robot's front point and heading, nothing fed forward (tick −1,
        a row of unknowns that no recorder keeps)."""
        pose, ok, _, frame = self._frame(self.clock.now_ns(), None)
        if ok[self.i]:
            x, y, th = pose[self.i]
            z = front_point(x, y, th, self.limits.l[self.i])
            self._pub.put(agent_payload(self.wire_index, -1, frame, time.time_ns(), 0.0, STOPPED,
                                        (float(z[0]), float(z[1]), 0.0, 0.0, float(th), 0.0), _UNKNOWN_ROW, (), "", ""),
                          self.clock.now_ns())

    def _finish(self, ending: Ending) -> None:
        for what, action in (("stop", self.link.stop), ("close", self.link.close)):
            try:
                action()
            except Exception as exc:  # the robot's stop is tried even if a step failed
                log.warning(f"{what} failed", robot=self.robot_id, error=str(exc))
        level = "info" if ending.end in (End.DURATION, End.OPERATOR) else "error"
        self._emit(Event(self._t(), EventKind.STOP, str(ending), (self.robot_id,), level, cause=ending.end,
                         data={"by": f"agent/{self.robot_id}", "ticks": self.ticks, "skipped": self.skipped,
                               "broadcasts_sent": self._pub.sent, "broadcasts_dropped": self._pub.dropped,
                               **delay_summary(self.delays)}))

    def _t(self) -> float:
        if self.lockstep or self._t0_mono is None:
            return self._tick_t
        return (self.clock.now_ns() - self._t0_mono) * 1e-9

    def _emit(self, event: Event) -> None:
        self._pub_events.put(event_payload(event))

    # ------------------------------------------------------------------ one tick

    def _frame(self, now_ns: int, k: int | None) -> tuple[np.ndarray, np.ndarray, float, int]:
        """The fleet's poses (n×3, wheel axis), which are tracked, the frame's age (s) and
        number: tick k's frame in lock-step, else the newest (from the pose source itself,
        if any)."""
        n = self._n
        if self.source is not None:
            frame = self.source.latest()
            bodies = [frame.bodies.get(b) for b in self.bodies]
            ok = np.array([b is not None and b.valid for b in bodies])
            pose = np.array([(b.x, b.y, b.theta) if b is not None else (np.nan,) * 3 for b in bodies])
            return pose, ok, (now_ns - frame.capture_ns) * 1e-9, frame.frame_number
        with self.inbox.cv:
            entry = self.inbox.frames.get(k) if k is not None else self.inbox.newest_frame
        if entry is None:
            return np.full((n, 3), np.nan), np.zeros(n, dtype=bool), math.inf, -1
        msg, rx = entry
        pose, valid = msg.pose, msg.valid
        if self._from_file is not None:
            pose, valid = pose[self._from_file], valid[self._from_file]
        ok = valid & np.isfinite(pose).all(axis=1)
        age = msg.age_s if self.lockstep else msg.age_s + (now_ns - rx) * 1e-9
        return pose, ok, age, msg.frame

    def _tick(self, k: int, deadline_ns: int, start: int) -> None:
        work = time.perf_counter_ns()
        i = self.i
        t = self._tick_t = k * self.period_ns * 1e-9
        self._apply_commands()
        lateness = (start - deadline_ns) * 1e-9
        pose, ok, age, frame = self._frame(start, k if self.lockstep else None)
        fresh = bool(ok[i]) and age <= self.max_frame_age_s
        z = front_point(pose[:, 0], pose[:, 1], pose[:, 2], self.limits.l)
        apart = z - z[i]
        near = ok & (np.hypot(apart[:, 0], apart[:, 1]) < self.radius)
        near[i] = True
        sensed = np.where(near[:, None], z, np.nan)
        heard, hearing = self.hearing.hear(self.inbox, k, start, z, pose[:, 2], ok)
        status = self.link.status()
        done = run_tick(self.law, self.gate, self.limits,
                        TickInput(t, heard, sensed, _ONE[bool(fresh)], [status], _ONE[self._send_failed], lateness,
                                  _ONE[not hearing.stale]), rows=self._rows)
        command = (float(done.v[0]), float(done.w[0]))
        seen = Seen(pose, z, fresh, age, lateness, status, hearing)
        if isinstance(self.link, WorldLink):  # the message is the world's command: nothing to send before it
            self._publish(k, t, frame, done, seen, work)
            self._send_failed = self._send(k, done.decision, command)
        else:  # the robot first, then what it was told
            self._send_failed = self._send(k, done.decision, command)
            self._publish(k, t, frame, done, seen, work)
        self._report(done.decision, hearing.stale)
        self.ticks += 1

    def _publish(self, k: int, t: float, frame: int, done: TickOutput, seen: Seen, work_ns: int) -> None:
        """This robot's one message of tick k (``agents/message.py``). The send_failed flag
        is this tick's send (a dry run's commands to the world go after the message: there,
        the previous tick's)."""
        self._pub.put(self._message.payload(k, t, frame, done, seen, self._send_failed, work_ns), self.clock.now_ns())

    def _send(self, k: int, decision: Decision, command: tuple[float, float]) -> bool:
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

    def _report(self, decision: Decision, stale: list[str]) -> None:
        """This robot's events (a stale neighbour named), and a policy's end of the run."""
        for event in decision.events:
            if self.robot_id in event.robots or not event.robots:
                if event.kind is Hold.STALE_NEIGHBOUR:
                    event = replace(event, reason=f"{event.reason}: {', '.join(dict.fromkeys(stale))}")
                elif event.kind is EventKind.HOLD_ALL:  # this agent's gate holds only its own robot
                    event = replace(event, reason=f"held: {event.cause.value} ({event.cause.why})")
                self._emit(replace(event, robots=(self.robot_id,)))
        if decision.ending:
            self.request_stop(decision.ending)
