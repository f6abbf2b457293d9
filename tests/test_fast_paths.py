"""The tick's shortcuts for the usual case give the very bits of the general path: the
straight robots' segments picked into the arcs, u within every limit, the law's per-edge
sums, the gate's settled rules and the law's search spared to the distance rule, and an
in-order frame copied at once."""

from dataclasses import replace

import numpy as np
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleetctl import RobotStatus
from fleetctl.config import parse_fleet
from fleetctl.control.geometry import ClosePairs, close_pairs, pair_distances
from fleetctl.control.kinematics import integrate_arc, unicycle_command
from fleetctl.control.law import _Sums
from fleetctl.session.gate import GateInput, SafetyGate
from fleetctl.session.poses import FleetPoses
from fleetctl.session.statuses import LinkStatuses
from fleetctl.types import BodyArrays, BodyPose, PoseFrame

seeds = st.integers(0, 2**32 - 1)


def _same(*pairs) -> bool:
    """Bit for bit, signed zeros included."""
    return all(np.asarray(a).tobytes() == np.asarray(b).tobytes() for a, b in pairs)


@settings(max_examples=200, deadline=None)
@given(seeds, st.integers(2, 40))
def test_integrate_arc_of_a_fleet_is_each_robots_alone(seed, n):
    """Some robots straight (w = 0 or nearly), the others turning: the fleet's step is the
    one each robot gets alone, where one branch serves the whole array (a small fleet's
    and a large one's mixed steps alike)."""
    rng = np.random.default_rng(seed)
    x, y, theta, v = rng.normal(size=(4, n))
    w = np.where(rng.random(n) < 0.4, rng.choice([0.0, -0.0, 1e-8, -3e-9], n), rng.normal(size=n))
    dt = 0.01 if rng.random() < 0.5 else rng.uniform(0.0, 0.02, n)
    fleet = integrate_arc(x, y, theta, v, w, dt)
    for k in range(n):
        one = integrate_arc(x[k:k + 1], y[k:k + 1], theta[k:k + 1], v[k:k + 1], w[k:k + 1],
                            dt if np.ndim(dt) == 0 else dt[k:k + 1])
        assert _same(*((a[k:k + 1], b) for a, b in zip(fleet, one))), k


@settings(max_examples=200, deadline=None)
@given(seeds, st.integers(2, 12))
def test_commands_within_the_limits_are_those_of_the_scaling_path(seed, n):
    """A robot within its limits gets the same (v, w, u) alone, where no limit binds and u
    is returned as it is, as in a fleet where another robot's limit binds (every row scaled
    by its k, 1 for it)."""
    rng = np.random.default_rng(seed)
    u = rng.normal(scale=0.3, size=(n, 2))
    theta = rng.uniform(-np.pi, np.pi, n)
    l, v_max, w_max = np.full(n, 0.15), np.full(n, 0.5), np.full(n, 2.0)
    u[0] = (5.0, 5.0)  # beyond both limits
    v, w, applied, saturated = unicycle_command(u, theta, l, v_max, w_max)
    assert saturated[0]
    for k in np.flatnonzero(~saturated):
        alone = unicycle_command(u[k:k + 1], theta[k:k + 1], l[:1], v_max[:1], w_max[:1])
        if not alone[3][0]:
            assert _same((alone[0], v[k:k + 1]), (alone[1], w[k:k + 1]), (alone[2], applied[k:k + 1])), k


@settings(max_examples=200, deadline=None)
@given(seeds, st.integers(1, 30), st.integers(1, 80))
def test_per_edge_sums_are_a_bincount_per_column(seed, n, edges):
    rng = np.random.default_rng(seed)
    rows = rng.permutation(n)[: rng.integers(1, n + 1)]
    dst = rng.choice(rows, edges)
    values = rng.normal(size=(edges, 2)) * 10.0 ** rng.integers(-8, 8, (edges, 2))
    expected = np.stack([np.bincount(dst, values[:, j], minlength=n) for j in (0, 1)], axis=-1)[rows]
    assert _same((_Sums(dst, rows, n)(values), expected))


class _Unsettled(SafetyGate):
    """The gate without its shortcuts: every rule computed every tick, no distance or pair known."""

    def check(self, inp):
        self._poses_settled = self._motors_settled = False
        self._settled_status = None
        return super().check(replace(inp, apart=0.0, pairs=None))


def _status(rng, healthy: bool) -> RobotStatus:
    if healthy:
        return RobotStatus(connected=True, link_age_s=0.0, battery_v=12.5, motors_enabled=True)
    return RobotStatus(connected=bool(rng.random() < 0.7), lost=bool(rng.random() < 0.3), link_age_s=0.0,
                       battery_v=float(rng.choice([12.5, 11.3, 10.8])), stalled=bool(rng.random() < 0.2),
                       motors_enabled=bool(rng.random() < 0.6))


def _read_only_statuses(statuses) -> LinkStatuses:
    out = LinkStatuses.of(statuses)
    for name in LinkStatuses.ARRAYS:
        getattr(out, name).flags.writeable = False
    return out


def _gate_inputs(rng, n: int, ticks: int, radius: float):
    """Runs of healthy ticks broken by troubles (stale poses, links, batteries, motors,
    close pairs), with the law's search known: its pairs, and its distance when it found none."""
    trouble, healthy = 0.0, None
    for k in range(ticks):
        if rng.random() < 0.15:
            trouble = rng.choice([0.0, 0.3])
        bad = rng.random(n) < trouble
        z = rng.uniform(-2.4, 2.4, (n, 2))
        if rng.random() < 0.2:
            z[1] = z[0] + rng.uniform(-0.2, 0.2, 2)
        r, s = close_pairs(z, radius)
        statuses = [_status(rng, not b) for b in bad]
        if not bad.any():  # healthy links: the same read-only arrays tick after tick, as the sim's
            healthy = healthy or _read_only_statuses(statuses)
            statuses = healthy
        yield GateInput(t=0.01 * k, z=z, theta=rng.uniform(-np.pi, np.pi, n), v=rng.normal(scale=0.3, size=n),
                        w=rng.normal(size=n), fresh=~bad | (rng.random(n) < 0.5),
                        statuses=statuses, send_failed=bad & (rng.random(n) < 0.2),
                        lateness_s=float(rng.choice([0.0, 0.1], p=[0.9, 0.1])), apart=0.0 if len(r) else radius,
                        pairs=ClosePairs(r, s, pair_distances(z, r, s), radius))


def _decision(d):
    return (d.stopped.tolist(), d.estop, [(e.kind, e.reason, e.robots) for e in d.events], d.ending, d.holds)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seeds, st.sampled_from(["auto", "operator"]))  # lab4_path is a path: the same for every example
def test_the_gate_decides_as_it_does_without_its_shortcuts(lab4_path, seed, link_resume):
    data = yaml.safe_load(lab4_path.read_text())
    data["safety"] = {**data.get("safety", {}), "link_resume": link_resume, "link_resume_s": 0.05,
                      "pose_resume_s": 0.05, "overrun_ticks": 2}
    fleet = parse_fleet(yaml.safe_dump(data))[0]
    ids = [r.id for r in fleet.robots]
    ours, full = SafetyGate(fleet, ids, np.full(len(ids), 0.15)), _Unsettled(fleet, ids, np.full(len(ids), 0.15))
    radius = fleet.avoidance.d + fleet.avoidance.width
    for inp in _gate_inputs(np.random.default_rng(seed), len(ids), 150, radius):
        assert _decision(ours.check(inp)) == _decision(full.check(inp)), inp.t
        assert _same((ours.active, full.active))


@settings(max_examples=100, deadline=None)
@given(seeds, st.integers(1, 10))
def test_an_in_order_frame_updates_the_poses_as_body_by_body(seed, n):
    """Frames with every body tracked (copied at once) and with some untracked: the poses,
    freshness and ages are those of the same frames read body by body."""
    rng = np.random.default_rng(seed)
    names = tuple(f"b{k}" for k in range(n))
    arrays, bodies = FleetPoses(names, 0.05), FleetPoses(names, 0.05)
    for k in range(30):
        pose, valid = rng.normal(size=(n, 3)), rng.random(n) < (1.0 if rng.random() < 0.6 else 0.7)
        capture, now = 10_000_000 * k, 10_000_000 * k + int(rng.integers(0, 80_000_000))
        by_name = {name: BodyPose(*map(float, pose[j]), bool(valid[j])) for j, name in enumerate(names)}
        got = arrays.update(PoseFrame(BodyArrays(names, pose, valid), capture, now), now)
        want = bodies.update(PoseFrame(by_name, capture, now), now)
        assert _same(*zip(got, want), (arrays.pose, bodies.pose), (arrays.seen, bodies.seen)), k
