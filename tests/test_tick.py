"""The one tick (session/tick.py): the central loop's rows and an agent's row are the same
numbers, and a held robot broadcasts ν = 0 in both, whatever the law computed for it."""

import threading
from dataclasses import replace

import numpy as np
import pytest
import zenoh

from fleetctl import RobotStatus
from fleetctl.agents.agent import Agent
from fleetctl.agents.hearing import HearingRule
from fleetctl.agents.inbox import Inbox
from fleetctl.agents.net import config_for, free_loopback_port
from fleetctl.agents.wire import BroadcastMsg, FrameMsg
from fleetctl.config import load_fleet_with_source
from fleetctl.control.kinematics import front_point
from fleetctl.control.law import Broadcast, ContainmentLaw
from fleetctl.reasons import End, Ending, Hold
from fleetctl.session.adapters import open_adapters
from fleetctl.clock import SimClock
from fleetctl.session.gate import SafetyGate
from fleetctl.session.loop import ControlLoop
from fleetctl.session.tick import LimitArrays, TickInput, run_tick
from fleetctl.sinks.base import Sink

OK = RobotStatus(connected=True, link_age_s=0.0, motors_enabled=True)
PERIOD_NS = 10_000_000
HELD = "R1"  # a follower: it hears the leaders' ν of its own tick and the followers' of the last


@pytest.fixture
def sim8(sim8_path):
    return load_fleet_with_source(sim8_path)[0]


def _poses(fleet, ids, k):
    """Start poses moved a little with k, so that two ticks differ."""
    pose = np.array([fleet.start_pose(rid) for rid in ids], dtype=float)
    return pose + 0.01 * k


def _central(fleet, law, limits, ticks, held_at):
    """The whole fleet's ticks 0..ticks−1; HELD's pose is stale from tick ``held_at``."""
    ids, gate, before, outs = law.graph.ids, SafetyGate(fleet, law.graph.ids, limits.l), None, []
    n = len(ids)
    for k in range(ticks):
        pose = _poses(fleet, ids, k)
        z = front_point(pose[:, 0], pose[:, 1], pose[:, 2], limits.l)
        fresh = np.ones(n, dtype=bool)
        fresh[ids.index(HELD)] = k < held_at
        heard = (before or Broadcast.silent(n)).heard(z, pose[:, 2])
        out = run_tick(law, gate, limits, TickInput(k * PERIOD_NS * 1e-9, heard, z, fresh, [OK] * n,
                                                    np.zeros(n, dtype=bool), 0.0))
        outs.append(out)
        before = out.broadcast
    return outs


def _message(rid, k, b, j):
    return BroadcastMsg(rid, k, k * PERIOD_NS * 1e-9, 0, tuple(b.z[j]), tuple(b.nu[j]), float(b.theta[j]),
                        float(b.w[j]), False)


def _agent(fleet, law, limits, central, held_at):
    """HELD's own ticks, rows=[i], hearing its neighbours' broadcasts (the central ones) by
    the agents' rule; its own gate."""
    ids = law.graph.ids
    i = ids.index(HELD)
    rule = HearingRule(law, i, PERIOD_NS, fleet.telemetry.neighbour_timeout_s, lockstep=True)
    inbox, gate, outs = Inbox(keep_frames=True), SafetyGate(fleet, ids, limits.l), []
    radius = fleet.avoidance.d + fleet.avoidance.width
    for k in range(len(central)):
        for j in rule.neighbours:
            inbox.broadcast(_message(ids[j], k, central[k].broadcast, j), 0)
        pose = _poses(fleet, ids, k)
        z = front_point(pose[:, 0], pose[:, 1], pose[:, 2], limits.l)
        near = np.hypot(*(z - z[i]).T) < radius
        heard, hearing = rule.hear(inbox, k, 0, z, pose[:, 2], np.ones(len(ids), dtype=bool))
        out = run_tick(law, gate, limits, TickInput(k * PERIOD_NS * 1e-9, heard, np.where(near[:, None], z, np.nan),
                                                    np.array([k < held_at]), [OK], np.array([False]), 0.0,
                                                    np.array([not hearing.stale])), rows=[i])
        outs.append(out)
    return outs


def test_a_robot_computes_alone_what_the_fleet_computes_for_it_and_broadcasts_nu_0_held(sim8):
    law = ContainmentLaw(sim8.law_spec())
    limits = LimitArrays.of(sim8, law.graph.ids)
    i = law.graph.ids.index(HELD)
    central = _central(sim8, law, limits, 3, held_at=2)
    alone = _agent(sim8, law, limits, central, held_at=2)
    for k, (c, a) in enumerate(zip(central, alone)):
        assert a.stopped[0] == c.stopped[i] == (k == 2)
        assert (a.v[0], a.w[0]) == (c.v[i], c.w[i]) and np.array_equal(a.u[0], c.u[i])
        for name in ("nominal", "repulsive"):  # a follower alone knows too few leaders for its target
            assert np.array_equal(getattr(a.law, name)[i], getattr(c.law, name)[i]), (k, name)
        for name in ("z", "nu", "theta", "w"):
            assert np.array_equal(getattr(a.broadcast, name)[i], getattr(c.broadcast, name)[i]), (k, name)
    held = central[2]
    assert np.abs(held.law.nominal[i]).min() > 0, "the law fed a velocity forward for the held robot"
    assert held.broadcast.nu[i].tolist() == [0.0, 0.0] and held.v[i] == held.w[i] == 0.0
    assert np.abs(central[1].broadcast.nu[i]).min() > 0  # moving, it broadcasts the law's ν
    assert dict(held.decision.holds.robot) == {HELD: frozenset({Hold.STALE_POSE})}


class _Capture(Sink):
    def __init__(self):
        self.records = []

    def on_tick(self, record):
        self.records.append(record)


class _Untracked:
    """The simulated pose source, with one body untracked from tick ``after`` on."""

    def __init__(self, source, bodies, body, after):
        self.source, self.bodies, self.body, self.after, self.k = source, bodies, body, after, 0

    def latest(self):
        frame, self.k = self.source.latest(), self.k + 1
        if self.k <= self.after:
            return frame
        bodies = {b: frame.bodies.get(b) for b in self.bodies}
        bodies[self.body] = replace(bodies[self.body], valid=False)
        return replace(frame, bodies=bodies)

    def status(self):
        return self.source.status()


def test_the_central_loop_broadcasts_nu_0_for_a_held_robot(sim8):
    clock = SimClock()
    source, links, _, _ = open_adapters(sim8, clock, dry_run=True)
    source.start()
    for link in links.values():
        link.connect()
    capture = _Capture()
    bodies = [r.body_key for r in sim8.robots]
    loop = ControlLoop(sim8, _Untracked(source, bodies, sim8.robot(HELD).body_key, after=2), links, clock,
                       [capture], log_events=False)
    i = loop.ids.index(HELD)
    try:
        for _ in range(4):
            loop.step(clock.now_ns())
            rec = capture.records[-1]
            moving = ~rec.stopped
            assert np.array_equal(loop.broadcast.nu[moving], rec.nominal[moving])  # the law's ν
            clock.advance(loop.period_ns)
    finally:
        loop.stop_all(Ending(End.DURATION))
        source.close()
    held = capture.records[-1]
    assert held.stopped.tolist() == [k == i for k in range(len(loop.ids))]
    assert np.abs(held.nominal[i]).min() > 0 and loop.broadcast.nu[i].tolist() == [0.0, 0.0]


@pytest.fixture
def leader_agent(sim8):
    """R8, the main leader (it hears no one), on a loopback session, and its broadcasts."""
    session = zenoh.open(config_for(sim8.telemetry.model_copy(
        update={"listen": [f"tcp/127.0.0.1:{free_loopback_port()}"]})))
    got, heard = threading.Condition(), []
    ids = [r.id for r in sim8.robots]

    def take(sample):
        with got:
            heard.append(BroadcastMsg.decode(sample.payload.to_bytes(), ids))
            got.notify_all()

    sub = session.declare_subscriber("fleetctl/sim8/agent/R8", take)
    agent = Agent(sim8, "R8", session, lockstep=True)
    agent.link.connect()
    agent._t0_mono = 0
    yield agent, heard, got
    sub.undeclare()
    agent.link.close()
    session.close()


def test_an_agent_broadcasts_nu_0_for_its_held_robot_as_the_central_tick_does(sim8, leader_agent):
    agent, heard, got = leader_agent
    law = ContainmentLaw(sim8.law_spec())
    limits = LimitArrays.of(sim8, law.graph.ids)
    central = _central(sim8, law, limits, 2, held_at=2)
    i = agent.i
    for k, valid in ((0, True), (1, False)):
        tracked = np.array([valid or rid != "R8" for rid in agent.ids])
        agent.inbox.frame(FrameMsg(k, 0.0, 0, _poses(sim8, agent.ids, k), tracked), 0)
        agent._tick(k, k * PERIOD_NS, k * PERIOD_NS)
        with got:
            assert got.wait_for(lambda: any(m.tick == k for m in heard), timeout=60.0)
    moving, held = (next(m for m in heard if m.tick == k) for k in (0, 1))
    assert not moving.held and list(moving.nu) == central[0].broadcast.nu[i].tolist()  # the law's ν, bit for bit
    assert np.abs(central[1].law.nominal[i]).min() > 0  # what the law computed for it at tick 1
    assert held.held and held.nu == (0.0, 0.0) and held.w == 0.0
