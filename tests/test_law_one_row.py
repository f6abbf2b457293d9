"""One robot's step alone (``rows=[i]``, an agent's row) gives the very bits of the fleet's
step for that row: its repulsion from its own pairs, its own stage's edges, its target and
ν, its broadcast, and the pairs the gate's distance rule reads, whatever the fleet's size
(a dense search or a KD-tree's), close or coincident robots, and rows not sensed or unknown.

Robot i is handed what it hears in a lock-step run: an earlier stage's broadcast of this
tick, its own stage's and a later one's of the last tick."""

from dataclasses import replace

import numpy as np
import pytest

from fleetctl.config import load_fleet_with_source
from fleetctl.control.graph import Graph, Role
from fleetctl.control.law import Broadcast, ContainmentLaw
from fleetctl.control.reference import Rotation

N_TICKS = 12


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _grid_graph(rng: np.random.Generator, n: int = 120, leaders: int = 12) -> Graph:
    """Main leader 0, secondary leaders up to ``leaders``, followers after; every robot
    listens to an earlier one at least (so each is reached), and the edges are listed in a
    shuffled order, so that a robot's edges are scattered among the others'."""
    l_edges, f_edges = [], []
    for i in range(1, n):
        pool = range(min(i, leaders)) if i < leaders else range(n)
        js = {int(rng.integers(min(i, leaders)))} | set(rng.choice(pool, size=int(rng.integers(0, 4))).tolist())
        for j in sorted(js - {i}):
            (l_edges if i < leaders else f_edges).append((i, j))
    lo, fo = rng.permutation(len(l_edges)), rng.permutation(len(f_edges))
    l_edges, f_edges = np.array(l_edges)[lo], np.array(f_edges)[fo]
    return Graph(
        ids=tuple(f"G{k}" for k in range(n)),
        roles=(Role.main_leader,) + (Role.leader,) * (leaders - 1) + (Role.follower,) * (n - leaders),
        main=0, leaders=np.arange(leaders), followers=np.arange(leaders, n),
        leader_dst=l_edges[:, 0], leader_src=l_edges[:, 1], leader_c=rng.uniform(-0.6, 0.6, (len(l_edges), 2)),
        follower_dst=f_edges[:, 0], follower_src=f_edges[:, 1], follower_a=rng.uniform(0.2, 2.0, len(f_edges)),
    )


def _stage(law: ContainmentLaw) -> np.ndarray:
    return np.array([law.stage(i) for i in range(law.graph.n)])


def _positions(rng: np.random.Generator, n: int) -> np.ndarray:
    """A grid with spacing about the field's radius, jittered: many pairs in the annulus,
    some closer than d, two robots at one point."""
    side = int(np.ceil(np.sqrt(n)))
    grid = 0.27 * np.stack(np.divmod(np.arange(n), side), axis=1).astype(float)
    z = grid + rng.normal(scale=0.06, size=(n, 2))
    z[n - 1] = z[n - 2]
    return z


def _sensed(rng: np.random.Generator, z: np.ndarray) -> np.ndarray:
    """z with about one row in six not sensed."""
    return np.where((rng.random(len(z)) < 1 / 6)[:, None], np.nan, z)


def _agent_sensed(z: np.ndarray, i: int, radius: float) -> np.ndarray:
    """What robot i's agent senses: itself and the robots within the field's radius."""
    near = np.hypot(*(z - z[i]).T) < radius
    near[i] = True
    return np.where(near[:, None], z, np.nan)


def _assert_row(law, t, heard, sensed, stage, out, sent, i):
    mine = Broadcast(heard.z, np.where((stage < stage[i])[:, None], sent.nu, heard.nu), heard.theta, heard.w)
    alone, told = law.step(t, mine, sensed, rows=[i])
    for name in ("target", "nominal", "repulsive", "u"):
        assert _same(getattr(alone, name)[i], getattr(out, name)[i]), (name, i)
    assert _same(told.nu[i], sent.nu[i]), i
    others = np.arange(law.graph.n) != i
    assert _same(told.nu[others], mine.nu[others]), i  # nothing else published
    assert _same(told.z, heard.z) and _same(told.theta, heard.theta) and _same(told.w, heard.w)
    assert alone.apart == out.apart and (alone.pairs is None) == (out.pairs is None), i
    if out.pairs is not None:
        for name in ("r", "s", "distance"):
            assert _same(getattr(alone.pairs, name), getattr(out.pairs, name)), (name, i)
        assert alone.pairs.radius == out.pairs.radius
        gate = 0.75 * law.spec.repulsion.d  # the pairs the gate's distance rule takes
        assert all(_same(a, b) for a, b in zip(alone.pairs.within(gate), out.pairs.within(gate)))


def _check_ticks(law: ContainmentLaw, rng: np.random.Generator, z0: np.ndarray, drift: float) -> int:
    """N_TICKS ticks of every row alone against the fleet's step; how many pairs were close."""
    g, stage, radius = law.graph, _stage(law), law.radius
    heard = Broadcast(z0, rng.normal(size=(g.n, 2)), rng.uniform(-np.pi, np.pi, g.n), rng.normal(size=g.n))
    close = 0
    for k in range(N_TICKS):
        t = 0.37 * k
        z = z0 + drift * rng.normal(size=z0.shape)
        if k % 4 == 3:  # an unknown robot, a neighbour of many
            z[int(rng.integers(g.n))] = np.nan
        heard = heard.heard(z, heard.theta + 0.01)
        if k % 2 == 0:  # one sensed table for every row
            sensed = _sensed(rng, z)
            out, sent = law.step(t, heard, sensed)
            close += 0 if out.pairs is None else len(out.pairs.r)
            for i in range(g.n):
                _assert_row(law, t, heard, sensed, stage, out, sent, i)
        else:  # each row with what its agent senses
            for i in range(g.n):
                sensed = _agent_sensed(z, i, radius)
                out, sent = law.step(t, heard, sensed)
                close += 0 if out.pairs is None else len(out.pairs.r)
                _assert_row(law, t, heard, sensed, stage, out, sent, i)
        heard = Broadcast(z, sent.nu, heard.theta, rng.normal(size=g.n))
    return close


@pytest.fixture(params=["sim8", "lab4"])
def shipped(request):
    return load_fleet_with_source(request.getfixturevalue(f"{request.param}_path"))[0]


@pytest.mark.parametrize("measured", [False, True])
@pytest.mark.parametrize("rotation", [Rotation.trajectory_heading, Rotation.main_leader_heading])
def test_a_shipped_fleets_row_alone_is_its_row_of_the_fleet(shipped, measured, rotation):
    law = ContainmentLaw(replace(shipped.law_spec(), measured=measured, rotation=rotation))
    rng = np.random.default_rng(3)
    z0 = rng.uniform(-0.4, 0.4, (law.graph.n, 2))
    assert _check_ticks(law, rng, z0, drift=0.05) > 0  # the field acts


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("measured", [False, True])
def test_a_large_fleets_row_alone_is_its_row_of_the_fleet(sim8_path, seed, measured):
    rng = np.random.default_rng(seed)
    spec = load_fleet_with_source(sim8_path)[0].law_spec()
    law = ContainmentLaw(replace(spec, graph=_grid_graph(rng), measured=measured,
                                 rotation=Rotation.main_leader_heading))
    assert _check_ticks(law, rng, _positions(rng, law.graph.n), drift=0.02) > 100


def test_a_row_alone_without_the_field_is_its_row_of_the_fleet(sim8_path):
    spec = load_fleet_with_source(sim8_path)[0].law_spec()
    law = ContainmentLaw(replace(spec, repulsion=replace(spec.repulsion, enabled=False)))
    rng = np.random.default_rng(5)
    assert _check_ticks(law, rng, rng.uniform(-0.4, 0.4, (law.graph.n, 2)), drift=0.05) == 0
