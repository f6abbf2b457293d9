"""The safety gate's rules, tick by tick: who is stopped, why, and what the others do."""

from dataclasses import replace

import numpy as np
import pytest
import yaml

from fleetctl import RobotStatus
from fleetctl.config import parse_fleet
from fleetctl.control.geometry import inside_fence
from fleetctl.control.law import repulsion_pairs
from fleetctl.reasons import End, Hold
from fleetctl.session.gate import GateInput, SafetyGate

OK = RobotStatus(connected=True, link_age_s=0.05, battery_v=12.5, motors_enabled=True)
N = 4


def _gate(lab4_path, **safety):
    data = yaml.safe_load(lab4_path.read_text())
    data["safety"] = safety
    fleet = parse_fleet(yaml.safe_dump(data))[0]
    return SafetyGate(fleet, [r.id for r in fleet.robots], np.full(N, 0.15)), fleet


def _input(t, fresh=(True,) * N, z=None, v=0.3, w=0.5, statuses=None, failed=None, late=0.0, theta=None):
    z = np.array([[-0.9, -1.0], [-0.3, -1.0], [0.3, -1.0], [0.9, -1.0]]) if z is None else np.asarray(z, float)
    return GateInput(
        t=t, z=z, theta=np.full(N, np.pi / 2) if theta is None else np.asarray(theta, float),
        v=np.full(N, v), w=np.full(N, w), fresh=np.array(fresh), statuses=statuses or [OK] * N,
        send_failed=np.zeros(N, bool) if failed is None else np.array(failed), lateness_s=late,
    )


def _run(gate, inputs):
    return [gate.check(i) for i in inputs]


def test_stale_pose_stops_only_that_robot_then_resumes_after_fresh_time(lab4_path):
    gate, _ = _gate(lab4_path, pose_resume_s=0.3)
    d0 = gate.check(_input(0.0))
    assert not d0.stopped.any()
    d1 = gate.check(_input(0.01, fresh=(True, False, True, True)))
    assert d1.stopped.tolist() == [False, True, False, False]
    assert [(e.kind, e.robots, e.cause) for e in d1.events] == [(Hold.STALE_POSE, ("R2",), Hold.STALE_POSE)]
    assert gate.reasons("R2") == {Hold.STALE_POSE} and gate.reasons("R1") == set()
    # fresh again: held until 0.3 s of fresh poses
    ts = np.arange(0.02, 0.40, 0.01)
    decisions = _run(gate, [_input(t) for t in ts])
    resumed = next(t for t, d in zip(ts, decisions) if not d.stopped[1])
    assert resumed == pytest.approx(0.02 + 0.3, abs=0.011)
    assert any(e.kind == "resume" for d in decisions for e in d.events)


@pytest.mark.parametrize("policy", ["hold_all", "stop_all"])
def test_stale_pose_policies(lab4_path, policy):
    gate, _ = _gate(lab4_path, on_stale_pose=policy)
    gate.check(_input(0.0))
    d = gate.check(_input(0.01, fresh=(True, False, True, True)))
    if policy == "hold_all":
        assert d.stopped.all() and d.ending is None
        assert any(e.kind == "hold_all" for e in d.events)
    else:
        assert d.ending.end is End.SAFETY and "R2" in d.ending.detail


def test_no_pose_at_all_stops_every_robot(lab4_path):
    gate, _ = _gate(lab4_path)
    gate.check(_input(0.0))
    d = gate.check(_input(0.01, fresh=(False,) * N))
    assert d.stopped.all() and Hold.NO_POSES in gate.holds


def test_hard_distance_estops_the_pair_and_latches(lab4_path):
    gate, fleet = _gate(lab4_path)  # default hard limit 0.75 d = 0.15 m
    z = [[-0.9, -1.0], [0.0, 0.0], [0.14, 0.0], [0.9, -1.0]]
    d = gate.check(_input(0.0, z=z))
    assert d.stopped.tolist() == [False, True, True, False] and d.estop == [1, 2]
    z_far = [[-0.9, -1.0], [0.0, 0.0], [0.5, 0.0], [0.9, -1.0]]
    later = gate.check(_input(0.01, z=z_far))
    assert later.stopped.tolist() == [False, True, True, False] and later.estop == []  # latched, sent once
    # below d and closing fast: stopped before the hard limit is crossed
    gate2, _ = _gate(lab4_path)
    approach = [[-0.9, -1.0], [0.0, 0.0], [0.19, 0.0], [0.9, -1.0]]
    theta = [np.pi / 2, 0.0, np.pi, np.pi / 2]  # R2 and R3 face each other
    d = gate2.check(_input(0.0, z=approach, v=0.1, w=0.0, theta=theta))
    assert d.estop == [1, 2]
    slow = _gate(lab4_path)[0].check(_input(0.0, z=approach, v=0.005, w=0.0, theta=theta))
    assert slow.estop == []  # at 5 mm/s the limit is not reached within the lookahead
    gate_all, _ = _gate(lab4_path, on_hard_distance="all")
    d = gate_all.check(_input(0.0, z=z))
    assert d.stopped.all() and d.ending.end is End.SAFETY


def test_geofence_stops_a_robot_that_would_leave(lab4_path):
    fence = {"min": [-2.0, -1.2], "max": [2.0, 2.0], "margin": 0.05, "lookahead_s": 1.0}
    gate, _ = _gate(lab4_path, geofence=fence)
    theta = [np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2]  # R3 faces the fence at y = -1.2
    d = gate.check(_input(0.0, v=0.3, w=0.0, theta=theta))
    assert d.stopped.tolist() == [False, False, True, False]
    assert any(e.kind == "geofence" and e.robots == ("R3",) for e in d.events)
    # turned around, it may move again
    d = gate.check(_input(0.01, v=0.3, w=0.0))
    assert not d.stopped.any()


def test_polygon_fence_in_either_orientation():
    from fleetctl.config import Geofence

    square = [(0, 0), (2, 0), (2, 2), (0, 2)]
    pts = np.array([[1, 1], [0.05, 1], [3, 1], [1, 1.95]])
    for poly in (square, square[::-1], square + square[:1]):  # either way round, open or closed
        fence = Geofence(polygon=poly, margin=0.1)
        assert inside_fence(pts, fence).tolist() == [True, False, False, False]


def test_lost_link_marks_robot_lost_holds_others_and_resumes_by_rule(lab4_path):
    gate, _ = _gate(lab4_path, link_resume="auto", link_resume_s=0.5)
    gate.check(_input(0.0))
    lost = RobotStatus(connected=False, lost=True)
    d = gate.check(_input(0.01, statuses=[OK, lost, OK, OK]))
    assert d.stopped.all()  # default policy hold_all
    assert {e.kind for e in d.events} >= {"link_lost", "hold_all"}
    ts = np.arange(0.02, 0.8, 0.01)
    decisions = _run(gate, [_input(t) for t in ts])
    back = next(t for t, d in zip(ts, decisions) if not d.stopped.any())
    assert back == pytest.approx(0.02 + 0.5, abs=0.011)


def test_operator_confirms_a_reconnected_robot(lab4_path):
    gate, _ = _gate(lab4_path, on_link_lost="continue")
    gate.check(_input(0.0))
    d = gate.check(_input(0.01, failed=[False, False, True, False]))
    assert d.stopped.tolist() == [False, False, True, False]
    for t in np.arange(0.02, 3.0, 0.1):
        assert gate.check(_input(t)).stopped[2]  # healthy, but waits for the operator
    gate.confirm_resume("R3")
    assert not gate.check(_input(3.0)).stopped.any()


def test_repeated_overruns_hold_all(lab4_path):
    gate, _ = _gate(lab4_path, overrun_s=0.02, overrun_ticks=3, overrun_release_s=0.02)
    late = [gate.check(_input(0.01 * k, late=0.05)).stopped.all() for k in range(3)]
    assert late == [False, False, True]
    on_time = [gate.check(_input(0.1 + 0.01 * k)).stopped.all() for k in range(3)]
    assert on_time == [True, True, False]


def test_battery_warns_then_stops_and_stall_stops(lab4_path):
    gate, _ = _gate(lab4_path)
    low = RobotStatus(connected=True, battery_v=11.3)
    flat = RobotStatus(connected=True, battery_v=10.8)
    stalled = RobotStatus(connected=True, battery_v=12.5, stalled=True)
    d = gate.check(_input(0.0, statuses=[low, OK, OK, OK]))
    assert not d.stopped.any() and [e.kind for e in d.events] == ["battery_low"]
    d = gate.check(_input(0.01, statuses=[flat, OK, OK, stalled]))
    assert d.stopped.tolist() == [True, False, False, True]
    d = gate.check(_input(0.02))
    assert d.stopped.tolist() == [True, False, False, True]  # flat battery and stall stay stopped


def test_motors_switched_off_are_commanded_zero_until_back_on(lab4_path):
    gate, _ = _gate(lab4_path, pose_resume_s=0.1)
    off = RobotStatus(connected=True, battery_v=12.5, motors_enabled=False)
    assert not gate.check(_input(0.0)).stopped.any()
    d = gate.check(_input(0.01, statuses=[OK, off, OK, OK]))
    assert d.stopped.tolist() == [False, True, False, False]
    assert any(e.kind == "motors_off" for e in d.events)
    ts = np.arange(0.02, 0.2, 0.01)
    back = next(t for t in ts if not gate.check(_input(t)).stopped[1])
    assert back == pytest.approx(0.12, abs=0.011)


def test_operator_confirmation_is_an_event(lab4_path):
    gate, _ = _gate(lab4_path)
    gate.confirm_resume("R2")
    d = gate.check(_input(0.0))
    assert [(e.kind, e.robots) for e in d.events] == [("operator_resume", ("R2",))]


def _with_counters(errors, **extra):
    return RobotStatus(connected=True, link_age_s=0.05, battery_v=12.5, motors_enabled=True,
                       counters={"frames": 1000 + errors, "bad_checksum": errors, **extra})


def test_link_errors_growing_fast_raise_one_warning_per_second(lab4_path):
    from fleetctl.reasons import EventKind

    gate, _ = _gate(lab4_path)
    events = []
    # R2's link gains 1 error every 0.1 s (10 per second), R1's gains 1 every 0.25 s (4 per second)
    for k in range(40):  # 4 s at 10 Hz
        t = k * 0.1
        statuses = [_with_counters(int(t / 0.25)), _with_counters(k, resyncs=k // 2), OK, OK]
        events += [(t, e) for e in gate.check(_input(t, statuses=statuses)).events]
    warned = [(t, e) for t, e in events if e.kind == EventKind.LINK_ERRORS]
    assert warned and all(e.robots == ("R2",) and e.level == "warning" for _, e in warned)
    times = [t for t, _ in warned]
    assert all(b - a >= 1.0 - 1e-9 for a, b in zip(times, times[1:]))  # rate-limited
    assert len(times) >= 3  # it keeps warning while the errors keep coming
    first = warned[0][1]
    assert first.data["errors"] > 5 and first.data["counters"]["bad_checksum"] > 0
    assert first.data["counters"]["resyncs"] > 0
    assert not gate.check(_input(4.0, statuses=[OK] * N)).stopped.any()  # a warning, not a stop


def test_link_errors_counted_from_the_first_report_not_from_zero(lab4_path):
    """A link that comes up with old errors in its cumulative counters is not flagged."""
    gate, _ = _gate(lab4_path)
    for k in range(20):
        statuses = [_with_counters(500), OK, OK, OK]
        assert not [e for e in gate.check(_input(k * 0.1, statuses=statuses)).events if e.kind == "link_errors"]
    # then 6 errors at once: flagged
    d = gate.check(_input(2.0, statuses=[_with_counters(506), OK, OK, OK]))
    assert [e.robots for e in d.events if e.kind == "link_errors"] == [("R1",)]


def _all_pairs_estops(z, v, w, theta, l, hard, d, lookahead_s):
    """The distance rule over every pair (the textbook form): the robots it e-stops."""
    from fleetctl.control.kinematics import front_velocity

    ahead = z + front_velocity(v, w, theta, l) * lookahead_s
    hit = set()
    for r in range(len(z)):
        for s in range(r + 1, len(z)):
            now, later = np.hypot(*(z[r] - z[s])), np.hypot(*(ahead[r] - ahead[s]))
            if now < hard or (now < d and later < hard):  # NaN (never seen) compares False
                hit |= {r, s}
    return sorted(hit)


@pytest.mark.parametrize("n", [12, 100])
def test_the_distance_rule_e_stops_the_robots_the_all_pairs_rule_stops(n):
    """Below and above DENSE_PAIRS_MAX (all pairs, then a KD-tree): the same robots."""
    from fleetctl.config.scenarios import scenario_fleet

    fleet = scenario_fleet("grid", n)
    ids = [r.id for r in fleet.robots]
    l = np.full(n, 0.15)
    rng = np.random.default_rng(3)
    for trial in range(20):
        z = rng.uniform(0, 0.4 * np.sqrt(n), (n, 2))  # dense enough for a few close pairs
        z[rng.random(n) < 0.1] = np.nan  # some never seen
        v, w, theta = rng.uniform(-0.5, 0.5, n), rng.uniform(-2, 2, n), rng.uniform(-3, 3, n)
        gate = SafetyGate(fleet, ids, l)
        inp = GateInput(t=0.0, z=z, theta=theta, v=v, w=w, fresh=np.ones(n, bool), statuses=[OK] * n,
                        send_failed=np.zeros(n, bool), lateness_s=0.0)
        expected = _all_pairs_estops(z, v, w, theta, l, gate.hard, gate.d, gate.cfg.distance_lookahead_s)
        assert gate.check(inp).estop == expected
        assert trial or expected  # the first configuration has close pairs: the test bites
        # given the pairs of the law's search (a larger radius), the rule searches no more
        _, pairs = repulsion_pairs(z, fleet.avoidance.field(), ~np.isnan(z[:, 0]))
        assert pairs.within(max(gate.hard, gate.d)) is not None
        assert SafetyGate(fleet, ids, l).check(replace(inp, pairs=pairs)).estop == expected


def test_close_pairs_are_a_kd_trees_pairs_in_its_order():
    """The one neighbour search lists the pairs a KD-tree lists, in the same order, so the
    law's sums over them are bit for bit a KD-tree's."""
    from scipy.spatial import cKDTree

    from fleetctl.control.geometry import close_pairs

    rng = np.random.default_rng(7)
    for trial in range(200):
        n = int(rng.integers(2, 40)) if trial < 150 else int(rng.integers(40, 400))
        z = rng.uniform(-1, 1, (n, 2)) * rng.uniform(0.05, 0.2) * np.sqrt(n)
        if trial % 10 == 0:
            z[: n // 2] = z[0]  # many points at one place
        r, s = close_pairs(z, 0.3)
        assert (r < s).all()
        tree = cKDTree(z).query_pairs(0.3, output_type="ndarray")
        assert list(zip(r.tolist(), s.tolist())) == list(map(tuple, tree.tolist()))
        assert trial or len(r) > 2


def test_the_hold_state_names_who_is_held_and_is_remade_only_on_a_change(lab4_path):
    """The decision's HoldState says who is held and why (what the progress line prints),
    and stays the same object while nothing changes."""
    gate, _ = _gate(lab4_path, pose_resume_s=0.3)
    stale = (True, False, True, True)
    first = gate.check(_input(0.0, fresh=stale)).holds
    assert dict(first.robot) == {"R2": frozenset({Hold.STALE_POSE})} and first.fleet == frozenset()
    assert first.summary() == "1 held: R2 stale_pose"
    assert gate.check(_input(0.01, fresh=stale)).holds is first
    later = [gate.check(_input(t)).holds for t in np.arange(0.02, 0.40, 0.01)]
    assert later[-1].robot == {} and later[-1].summary() == ""
    none = gate.check(_input(0.5, fresh=(False,) * N)).holds
    assert none.fleet == frozenset({Hold.NO_POSES}) and set(none.robot) == {"R1", "R2", "R3", "R4"}
