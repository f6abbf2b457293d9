"""The fleet-level paths of a tick (array frames, fleet links, the tree distance rule)
give what the robot-by-robot paths give, bit for bit."""

import dataclasses

import numpy as np

from fleetctl.config.scenarios import scenario_fleet
from fleetctl.session.adapters import open_adapters
from fleetctl.clock import SimClock
from fleetctl.session.loop import ControlLoop
from fleetctl.sinks.base import Sink
from fleetctl.types import PoseFrame


class _Keep(Sink):
    needs_distances = False

    def __init__(self):
        self.ticks = []

    def on_tick(self, rec):
        self.ticks.append((rec.pose.copy(), rec.v.copy(), rec.w.copy(), rec.stopped.copy(),
                           {rid: s for rid, s in rec.link_status.items()}, rec.send_failed))


class _OneByOne:
    """A link wrapper: the loop cannot drive it through the fleet-level object."""

    def __init__(self, inner):
        self.inner = inner

    def __getattr__(self, name):
        return getattr(self.inner, name)


class _DictFrames:
    """A pose source wrapper whose frames hold a plain dict of BodyPose, as NatNet's do."""

    def __init__(self, inner):
        self.inner = inner

    def latest(self):
        f = self.inner.latest()
        return dataclasses.replace(f, bodies={name: f.bodies[name] for name in f.bodies})

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _run(fleet, wrap: bool, seconds=2.0, close_at=None):
    clock = SimClock()
    source, links, _, _ = open_adapters(fleet, clock, dry_run=True)
    source.start()
    for link in links.values():
        link.connect()
    if wrap:
        links = {rid: _OneByOne(link) for rid, link in links.items()}
        source = _DictFrames(source)
    keep = _Keep()

    class _Closer(Sink):
        def on_tick(self, rec):
            if rec.tick == close_at:
                links["R3"].close()  # a link that goes away mid-run: its sends fail

    loop = ControlLoop(fleet, source, links, clock, [keep, _Closer()], log_events=False)
    loop.run(seconds)
    source.close()
    return loop, keep.ticks


def test_fleet_links_and_array_frames_give_the_same_run_as_one_robot_at_a_time():
    fleet = scenario_fleet("ring", 60)
    grouped, a = _run(fleet, wrap=False, close_at=50)
    single, b = _run(fleet, wrap=True, close_at=50)
    assert grouped._groups and not single._groups  # the two paths were taken
    assert len(a) == len(b) == 201
    for (pa, va, wa, sa, la, fa), (pb, vb, wb, sb, lb, fb) in zip(a, b):
        assert np.array_equal(pa, pb) and np.array_equal(va, vb) and np.array_equal(wa, wb)
        assert np.array_equal(sa, sb) and fa == fb
        assert la == lb  # every RobotStatus, field by field
    assert a[60][5] == ("R3",) and a[60][3][2]  # R3's link closed: its send failed, it is stopped


def test_a_frame_missing_some_bodies_keeps_their_last_pose():
    from adapters.sim import BodyArrays
    from fleetctl.session.poses import FleetPoses

    poses = FleetPoses(["a", "b", "c"], timeout_s=1.0)
    names = ("c", "a", "x")
    frame = PoseFrame(BodyArrays(names, np.array([[1.0, 2, 3], [4, 5, 6], [7, 8, 9]]),
                                 np.array([True, False, True]), {n: k for k, n in enumerate(names)}), 10, 10)
    fresh, _ = poses.update(frame, 10)
    assert fresh.tolist() == [False, False, True]  # a untracked, b absent, c fresh
    assert poses.pose[2].tolist() == [1.0, 2.0, 3.0] and poses.seen.tolist() == [False, False, True]
    assert frame.bodies["a"].valid is False and "x" in frame.bodies and len(frame.bodies) == 3


def test_the_record_carries_the_gates_statuses_as_arrays():
    fleet = scenario_fleet("grid", 16)
    for wrap in (False, True):
        clock = SimClock()
        source, links, _, _ = open_adapters(fleet, clock, dry_run=True)
        source.start()
        for link in links.values():
            link.connect()
        if wrap:
            links = {rid: _OneByOne(link) for rid, link in links.items()}
        seen = []

        class _Arrays(Sink):
            needs_distances = False

            def on_tick(self, rec):
                seen.append(rec.link_arrays)

        ControlLoop(fleet, source, links, clock, [_Arrays()], log_events=False).run(0.05)
        source.close()
        assert len(seen) == 6 and all(a.connected.all() and a.motors.all() and not a.lost.any() for a in seen)
