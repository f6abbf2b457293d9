"""control-law.md §4–§5: the repulsive field's properties and the laws' error dynamics."""

import math

import numpy as np
import pytest
import yaml

from fleetctl.config import Avoidance, parse_fleet
from fleetctl.law import P_FOCUS, ContainmentLaw, repulsion, rho
from fleetctl.reference import trajectory_point

AV = Avoidance(d=0.2, epsilon=0.5, w=0.1, rho_max=50.0)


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
    gain = AV.epsilon * rho(np.array([beta]), AV.d, AV.w, AV.rho_max)[0]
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


def _sim8_law(sim8_path, **changes):
    data = yaml.safe_load(sim8_path.read_text())
    data["avoidance"] = {"enabled": False}
    data.update(changes)
    return ContainmentLaw(parse_fleet(yaml.safe_dump(data))[0])


def test_main_leader_error_decays_like_tanh(sim8_path):
    law = _sim8_law(sim8_path)
    g = law.graph
    rng = np.random.default_rng(3)
    z = rng.uniform(-2, 2, (g.n, 2))
    t = 3.0
    out = law.compute(t, z, np.zeros(g.n))
    ref = trajectory_point(law.fleet.trajectory, t)
    e = z[g.main] - ref.p
    # ė_n = ν_n − ṁ = −k_m tanh(e_n), componentwise
    assert np.allclose(out.u[g.main] - ref.v, -law.fleet.gains.k_m * np.tanh(e), atol=1e-12)


def test_secondary_leader_error_dynamics(sim8_path):
    law = _sim8_law(sim8_path)
    g = law.graph
    z = np.random.default_rng(4).uniform(-2, 2, (g.n, 2))
    t = 7.0
    out = law.compute(t, z, np.zeros(g.n))
    ref = trajectory_point(law.fleet.trajectory, t)
    c, c_dot = law.formation_at(t, ref)
    for e_idx, (i, j) in enumerate(zip(g.leader_dst, g.leader_src)):
        e = z[i] - z[j] - c[e_idx]
        # ė_i = ν_i − ν_n − ċ = −k_f tanh(e_i)
        assert np.allclose(out.u[i] - out.u[j] - c_dot[e_idx], -law.fleet.gains.k_f * np.tanh(e), atol=1e-12)


def test_exact_followers_satisfy_the_containment_equations(sim8_path):
    law = _sim8_law(sim8_path, followers="exact")
    g = law.graph
    z = np.random.default_rng(5).uniform(-2, 2, (g.n, 2))
    out = law.compute(2.0, z, np.zeros(g.n))
    u = out.u
    for i in g.followers:
        nbrs = g.follower_src[g.follower_dst == i]
        e = sum(z[i] - z[j] for j in nbrs)
        # d_i ż_i − Σ_j ż_j = −k_c tanh(e_i)
        assert np.allclose(len(nbrs) * u[i] - u[nbrs].sum(axis=0), -law.fleet.gains.k_c * np.tanh(e), atol=1e-12)
    # and the targets are the convex combinations W z_L
    assert np.allclose(out.target[g.followers], law.W @ z[g.leaders])


def test_decentralized_followers_use_last_ticks_broadcast(sim8_path):
    law = _sim8_law(sim8_path)
    g = law.graph
    z = np.random.default_rng(6).uniform(-2, 2, (g.n, 2))
    first = law.compute(1.0, z, np.zeros(g.n))
    second = law.compute(1.01, z, np.zeros(g.n))
    i = g.followers[0]
    nbrs = g.follower_src[g.follower_dst == i]
    fed = sum(second.nominal[j] if j not in g.followers else first.nominal[j] for j in nbrs)
    e = sum(z[i] - z[j] for j in nbrs)
    assert np.allclose(second.nominal[i], (fed - law.fleet.gains.k_c * np.tanh(e)) / len(nbrs), atol=1e-12)
