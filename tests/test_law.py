"""control-law.md §4–§5: the repulsive field's properties and the laws' error dynamics."""

import math

import numpy as np
import pytest
import yaml

from fleetctl.config import parse_fleet
from fleetctl.control.law import (
    P_FOCUS,
    Broadcast,
    ContainmentLaw,
    Repulsion,
    repulsion,
    rho,
)
from fleetctl.control.reference import trajectory_point

AV = Repulsion(d=0.2, epsilon=0.5, width=0.1, rho_max=50.0)


def _pair(beta, angle=0.0):
    """Agent 0 at the origin, agent 1 at distance beta in direction angle."""
    return np.array([[0.0, 0.0], [beta * math.cos(angle), beta * math.sin(angle)]])


def test_field_is_zero_outside_the_annulus():
    for beta in [0.3000001, 0.5, 2.0]:
        assert np.array_equal(repulsion(_pair(beta), AV), np.zeros((2, 2)))
    assert np.allclose(repulsion(_pair(0.3), AV), 0.0, atol=1e-12)  # at β = d + w, up to rounding
    assert np.all(rho(np.array([0.30001, 0.31, 1.0]), 0.2, 0.1, 50.0) == 0.0)


def test_field_is_continuous_at_the_outer_edge_and_grows_inward():
    betas = 0.3 - np.logspace(-9, -2, 20)
    r = rho(betas, 0.2, 0.1, 50.0)
    assert r[0] < 1e-6  # → 0 as β ↑ d + w
    assert np.all(np.diff(r) > 0)  # larger as β decreases


def test_field_is_capped():
    betas = np.array([0.2, 0.2000001, 0.201, 0.15, 0.0])
    r = rho(betas, 0.2, 0.1, 50.0)
    assert np.all(r <= 50.0) and np.all(r[[0, 1, 3, 4]] == 50.0)
    psi = repulsion(_pair(0.2000001), AV)
    assert math.isclose(np.linalg.norm(psi[0]), math.sqrt(2) * AV.epsilon * 50.0, rel_tol=1e-12)


@pytest.mark.parametrize("angle", np.linspace(-math.pi, math.pi, 9))
def test_field_pushes_apart_and_turns_counter_clockwise(angle):
    beta = 0.25
    psi = repulsion(_pair(beta, angle), AV)
    away = -np.array([math.cos(angle), math.sin(angle)])  # from agent 1 towards agent 0
    ccw = np.array([-away[1], away[0]])  # counter-clockwise around agent 1
    gain = AV.epsilon * rho(np.array([beta]), AV.d, AV.width, AV.rho_max)[0]
    # ẑᵀ P ẑ = 1: radial part ερ (separating), tangential part ερ counter-clockwise
    assert math.isclose(psi[0] @ away, gain, rel_tol=1e-12)
    assert math.isclose(psi[0] @ ccw, gain, rel_tol=1e-12)
    assert np.allclose(psi[1], -psi[0])  # and symmetrically on the other agent
    assert np.allclose(np.linalg.eigvals(P_FOCUS), [1 + 1j, 1 - 1j]) or np.allclose(
        np.linalg.eigvals(P_FOCUS), [1 - 1j, 1 + 1j]
    )


def test_field_uses_only_agents_within_the_sensing_radius():
    z = np.array([[0.0, 0.0], [0.25, 0.0], [0.55, 0.0]])  # 0–1 close, 1–2 close, 0–2 far
    psi = repulsion(z, AV)
    alone = repulsion(z[:2], AV)
    assert np.allclose(psi[0], alone[0])  # agent 2 is beyond d + w of agent 0
    inactive = repulsion(z, AV, active=np.array([True, True, False]))
    assert np.allclose(inactive[:2], alone) and np.all(inactive[2] == 0)


def _kd_tree_repulsion(z, field, active):
    """The field as it was computed with a KD-tree's pairs (the reference for bit equality)."""
    from scipy.spatial import cKDTree

    psi = np.zeros_like(z)
    idx = np.flatnonzero(active)
    pairs = cKDTree(z[idx]).query_pairs(field.radius, output_type="ndarray")
    if len(pairs) == 0:
        return psi
    r, s = idx[pairs[:, 0]], idx[pairs[:, 1]]
    diff = z[r] - z[s]
    beta = np.hypot(diff[:, 0], diff[:, 1])
    gain = field.epsilon * rho(beta, field.d, field.width, field.rho_max)
    unit = np.nan_to_num(diff / beta[:, None])
    push = (gain[:, None] * unit) @ P_FOCUS.T
    np.add.at(psi, r, push)
    np.add.at(psi, s, -push)
    return psi


@pytest.mark.parametrize("n", [4, 8, 16, 17, 60])
def test_field_is_bit_for_bit_the_kd_trees(n):
    """Crowded fleets (several neighbours each, so the order of the sums matters), some
    robots not sensed: the field is exactly the one computed over a KD-tree's pairs."""
    rng = np.random.default_rng(n)
    for _ in range(30):
        z = rng.uniform(0, 0.15 * np.sqrt(n), (n, 2))
        active = rng.random(n) > 0.1
        ours = repulsion(z, AV, active)
        assert np.abs(ours).max() > 0
        assert np.array_equal(ours, _kd_tree_repulsion(z, AV, active))


def _sim8_fleet(sim8_path, avoid=False, **changes):
    data = yaml.safe_load(sim8_path.read_text())
    if not avoid:
        data["avoidance"] = {"enabled": False}
    data.update(changes)
    return parse_fleet(yaml.safe_dump(data))[0]


def _sim8_law(sim8_path, **changes):
    return ContainmentLaw(_sim8_fleet(sim8_path, **changes).law_spec())


def _step(law, t, z, before=None):
    """The whole fleet's law at t from front points z; ``before``: last tick's broadcasts."""
    heard = (before or Broadcast.silent(law.graph.n)).heard(z, np.zeros(law.graph.n))
    return law.step(t, heard)


def test_main_leader_error_decays_like_tanh(sim8_path):
    law = _sim8_law(sim8_path)
    g = law.graph
    rng = np.random.default_rng(3)
    z = rng.uniform(-2, 2, (g.n, 2))
    t = 3.0
    out, _ = _step(law, t, z)
    ref = trajectory_point(law.spec.trajectory, t)
    e = z[g.main] - ref.p
    # ė_n = ν_n − ṁ = −k_m tanh(e_n), componentwise
    assert np.allclose(out.u[g.main] - ref.v, -law.spec.k_m * np.tanh(e), atol=1e-12)


def test_secondary_leader_error_dynamics(sim8_path):
    law = _sim8_law(sim8_path)
    g = law.graph
    z = np.random.default_rng(4).uniform(-2, 2, (g.n, 2))
    t = 7.0
    out, _ = _step(law, t, z)
    ref = trajectory_point(law.spec.trajectory, t)
    c, c_dot = law.formation_at(t, ref)
    for e_idx, (i, j) in enumerate(zip(g.leader_dst, g.leader_src)):
        e = z[i] - z[j] - c[e_idx]
        # ė_i = ν_i − ν_n − ċ = −k_f tanh(e_i)
        assert np.allclose(out.u[i] - out.u[j] - c_dot[e_idx], -law.spec.k_f * np.tanh(e), atol=1e-12)


def test_exact_followers_satisfy_the_containment_equations(sim8_path):
    law = _sim8_law(sim8_path, followers="exact")
    g = law.graph
    z = np.random.default_rng(5).uniform(-2, 2, (g.n, 2))
    out, _ = _step(law, 2.0, z)
    u = out.u
    for i in g.followers:
        nbrs = g.follower_src[g.follower_dst == i]
        e = sum(z[i] - z[j] for j in nbrs)
        # d_i ż_i − Σ_j ż_j = −k_c tanh(e_i)
        assert np.allclose(len(nbrs) * u[i] - u[nbrs].sum(axis=0), -law.spec.k_c * np.tanh(e), atol=1e-12)
    # and the targets are the convex combinations W z_L
    assert np.allclose(out.target[g.followers], law.W @ z[g.leaders])


def test_decentralized_followers_use_last_ticks_broadcast(sim8_path):
    law = _sim8_law(sim8_path)
    g = law.graph
    z = np.random.default_rng(6).uniform(-2, 2, (g.n, 2))
    first, sent = _step(law, 1.0, z)
    second, _ = _step(law, 1.01, z, sent)
    i = g.followers[0]
    nbrs = g.follower_src[g.follower_dst == i]
    fed = sum(second.nominal[j] if j not in g.followers else first.nominal[j] for j in nbrs)
    e = sum(z[i] - z[j] for j in nbrs)
    assert np.allclose(second.nominal[i], (fed - law.spec.k_c * np.tanh(e)) / len(nbrs), atol=1e-12)


def test_the_law_keeps_no_state_between_ticks(sim8_path):
    law = _sim8_law(sim8_path)
    z = np.random.default_rng(8).uniform(-2, 2, (law.graph.n, 2))
    _, sent = _step(law, 1.0, z)
    again = [_step(law, 1.01, z, sent)[0].u for _ in range(2)]
    assert np.array_equal(again[0], again[1])  # same inputs, same command


@pytest.mark.parametrize("feedforward", ["nominal", "measured"])
def test_one_robot_computed_alone_from_what_it_hears_gets_the_fleet_command(sim8_path, feedforward):
    """Decentralized for real: robot i's row, computed with only its own front point, its
    neighbours' broadcasts and the positions within d + w, equals the central computation."""
    fleet = _sim8_fleet(sim8_path, avoid=True, feedforward=feedforward)
    law = ContainmentLaw(fleet.law_spec())
    g, radius = law.graph, fleet.avoidance.d + fleet.avoidance.width
    rng = np.random.default_rng(9)
    z = rng.uniform(-0.8, 0.8, (g.n, 2))
    theta = rng.uniform(-np.pi, np.pi, g.n)
    previous = Broadcast(z, rng.normal(size=(g.n, 2)), theta, rng.normal(size=g.n))  # last tick's
    out, sent = law.step(4.0, previous.heard(z, theta))
    stage = np.full(g.n, 2)  # main leader 0, secondary leaders 1, followers 2
    stage[g.secondary], stage[g.main] = 1, 0
    assert np.linalg.norm(z[:, None] - z[None], axis=-1)[np.triu_indices(g.n, 1)].min() < radius  # avoidance acts
    for i in range(g.n):
        listens = set(g.leader_src[g.leader_dst == i]) | set(g.follower_src[g.follower_dst == i])
        if i in g.secondary:
            listens.add(g.main)  # main_leader_heading: the main leader's heading and turn rate
        known = np.zeros(g.n, dtype=bool)
        known[[i, *listens]] = True
        # what i heard: an earlier stage's broadcast of this tick, else last tick's
        nu = np.where((stage < stage[i])[:, None], sent.nu, previous.nu)
        heard = Broadcast(np.where(known[:, None], z, np.nan), np.where(known[:, None], nu, np.nan),
                          np.where(known, theta, np.nan), np.where(known, previous.w, np.nan))
        near = np.linalg.norm(z - z[i], axis=1) < radius
        alone, mine = law.step(4.0, heard, np.where(near[:, None], z, np.nan), rows=[i])
        assert np.array_equal(alone.nominal[i], out.nominal[i]), i
        assert np.allclose(alone.repulsive[i], out.repulsive[i], rtol=0, atol=1e-15), i
        assert np.array_equal(mine.nu[i], sent.nu[i]) or feedforward == "measured", i


def test_exact_followers_refuse_to_run_for_one_robot(sim8_path):
    law = _sim8_law(sim8_path, followers="exact")
    z = np.zeros((law.graph.n, 2))
    heard = Broadcast.silent(law.graph.n).heard(z, np.zeros(law.graph.n))
    with pytest.raises(ValueError, match="exact"):
        law.step(0.0, heard, rows=[int(law.graph.followers[0])])
