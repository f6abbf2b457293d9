"""control-law.md §1: the decoupling matrix, the unicycle mapping and its limits."""

import numpy as np
import pytest

from fleetctl.control.kinematics import (
    front_point,
    front_velocity,
    integrate_arc,
    unicycle_command,
)

rng = np.random.default_rng(7)


@pytest.mark.parametrize("theta", rng.uniform(-np.pi, np.pi, 20))
def test_mapping_and_decoupling_matrix_are_inverse(theta):
    """A(θ) [v, w]ᵀ after (v, w) = A(θ)⁻¹ u gives u back, and det A(θ) = l (the front point
    is controllable for l > 0); A is built from its columns as the code applies it."""
    l = np.full(1, 0.15)
    th = np.full(1, theta)
    u = rng.normal(size=(1, 2))
    v, w, _, _ = unicycle_command(u, th, l, np.full(1, np.inf), np.full(1, np.inf))
    assert np.allclose(front_velocity(v, w, th, l), u, atol=1e-12)
    a = np.stack([front_velocity(np.ones(1), np.zeros(1), th, l)[0],
                  front_velocity(np.zeros(1), np.ones(1), th, l)[0]], axis=-1)
    assert np.isclose(np.linalg.det(a), 0.15)


def test_command_realises_front_point_velocity():
    n, l, dt = 50, 0.15, 0.01
    x, y, th = rng.normal(size=n), rng.normal(size=n), rng.uniform(-np.pi, np.pi, n)
    u = rng.normal(scale=0.3, size=(n, 2))
    inf = np.full(n, np.inf)
    v, w, u_applied, sat = unicycle_command(u, th, np.full(n, l), inf, inf)
    assert not sat.any() and np.array_equal(u_applied, u)
    # ż = A(θ)[v, w]ᵀ equals u exactly at the current heading
    zdot = front_velocity(v, w, th, np.full(n, l))
    assert np.allclose(zdot, u, atol=1e-12)
    # one exact-arc step moves the front point by u·Δt up to the hold error: ż turns with θ,
    # |A(θ + wt) − A(θ)| [v, w] ≤ |w| t |u|, so the error is at most |u| |w| Δt² / 2
    z0 = front_point(x, y, th, l)
    x1, y1, th1 = integrate_arc(x, y, th, v, w, dt)
    z1 = front_point(x1, y1, th1, l)
    err = np.linalg.norm(z1 - z0 - u * dt, axis=1)
    bound = np.linalg.norm(u, axis=1) * np.abs(w) * dt * dt / 2
    assert np.all(err <= bound * (1 + 1e-9) + 1e-15)
    assert np.all(err >= 0.5 * bound)  # and it is that hold error, not something else


def test_arc_integration_is_exact_for_a_circle():
    # v = 1, w = 1: a unit circle; a quarter turn ends at (1, 1) from the origin heading +x
    x, y, th = integrate_arc(np.zeros(1), np.zeros(1), np.zeros(1), np.ones(1), np.ones(1), np.pi / 2)
    assert np.allclose([x[0], y[0], th[0]], [1.0, 1.0, np.pi / 2], atol=1e-12)
    # w = 0 is a straight segment
    x, y, th = integrate_arc(np.zeros(1), np.zeros(1), np.full(1, 0.5), np.full(1, 2.0), np.zeros(1), 1.0)
    assert np.allclose([x[0], y[0]], [2 * np.cos(0.5), 2 * np.sin(0.5)], atol=1e-12)


def test_limits_scale_u_and_keep_its_direction():
    n, l = 200, 0.15
    th = rng.uniform(-np.pi, np.pi, n)
    u = rng.normal(scale=2.0, size=(n, 2))
    v_max, w_max = np.full(n, 0.5), np.full(n, 2.0)
    v, w, u_applied, sat = unicycle_command(u, th, np.full(n, l), v_max, w_max)
    assert np.all(np.abs(v) <= 0.5 + 1e-12) and np.all(np.abs(w) <= 2.0 + 1e-12)
    assert sat.any() and not sat.all()
    # same direction: u_applied = k u with 0 < k <= 1, and k < 1 exactly where saturated
    k = np.einsum("ij,ij->i", u_applied, u) / np.einsum("ij,ij->i", u, u)
    assert np.allclose(u_applied, k[:, None] * u, atol=1e-12)
    assert np.all((k > 0) & (k <= 1 + 1e-12))
    assert np.array_equal(sat, k < 1 - 1e-12)
    # and the commands are those of the scaled u, not per-wheel clipping
    v2, w2, _, _ = unicycle_command(u_applied, th, np.full(n, l), np.full(n, np.inf), np.full(n, np.inf))
    assert np.allclose(v, v2) and np.allclose(w, w2)
    # a saturated robot sits on one of its limits
    on_limit = np.isclose(np.abs(v), 0.5) | np.isclose(np.abs(w), 2.0)
    assert np.all(on_limit[sat])
