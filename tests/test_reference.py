"""control-law.md §3 and §6: trajectories, scaling and ċ_ji against finite differences."""

import math

import numpy as np
import pytest

from fleetctl.config.models import (
    Circle,
    CosineScale,
    Lemniscate,
    Line,
    PiecewiseLinearScale,
)
from fleetctl.control.reference import (
    Rotation,
    formation_angle,
    formation_vectors,
    scale,
    trajectory_point,
)

TRAJECTORIES = [
    Lemniscate(kind="lemniscate", center=(0.3, -0.2), a=2.0, b=1.5, period=72, start_time=1.0),
    Circle(kind="circle", center=(1.0, 1.0), radius=0.8, period=30, phase=0.4),
    Line(kind="line", start=(0.0, 1.0), direction=(3.0, 4.0), speed=0.2),
]
TIMES = np.linspace(0.0, 70.0, 15)


def _fd(f, t, h=1e-5):
    return (np.asarray(f(t + h)) - np.asarray(f(t - h))) / (2 * h)


@pytest.mark.parametrize("traj", TRAJECTORIES, ids=lambda t: t.kind)
def test_trajectory_derivatives(traj):
    for t in TIMES:
        ref = trajectory_point(traj, t)
        assert np.allclose(ref.v, _fd(lambda s: trajectory_point(traj, s).p, t), atol=1e-8)
        assert np.allclose(ref.a, _fd(lambda s: trajectory_point(traj, s).v, t), atol=1e-8)
        heading = lambda s: trajectory_point(traj, s).heading  # noqa: E731
        d_heading = (heading(t + 1e-5) - heading(t - 1e-5)) / 2e-5
        assert math.isclose(ref.heading_rate, d_heading, abs_tol=1e-6)


def test_lemniscate_is_gerono_and_starts_at_the_crossing():
    traj = Lemniscate(kind="lemniscate", a=2.0, b=2.0, period=72)
    p0 = trajectory_point(traj, 0.0)
    assert np.allclose(p0.p, 0.0) and math.isclose(p0.heading, math.atan2(2.0, 2.0))
    for t in TIMES:
        x, y = trajectory_point(traj, t).p
        assert math.isclose(x**4, 4.0 * (x * x - y * y), abs_tol=1e-12)  # x⁴ = A²(x² − y²)
    speeds = [np.hypot(*trajectory_point(traj, t).v) for t in np.linspace(0, 72, 7201)]
    assert min(speeds) > 0.0 and math.isclose(max(speeds), 0.2468, abs_tol=1e-3)  # ‖ṁ‖ ≤ 0.247


@pytest.mark.parametrize(
    "scaling",
    [
        CosineScale(kind="cosine", amplitude=0.25, period=72),
        PiecewiseLinearScale(kind="piecewise_linear", points=[(0, 1.0), (10, 1.5), (30, 0.8)]),
    ],
    ids=["cosine", "piecewise"],
)
def test_scaling_derivative(scaling):
    for t in [1.0, 5.0, 12.3, 25.0, 40.0]:
        s, s_dot = scale(scaling, t)
        assert math.isclose(s_dot, _fd(lambda u: scale(scaling, u)[0], t), abs_tol=1e-7)
    assert math.isclose(scale(CosineScale(kind="cosine", amplitude=0.25, period=72), 36.0)[0], 1.5)


@pytest.mark.parametrize("traj", TRAJECTORIES[:2], ids=lambda t: t.kind)
def test_formation_vector_derivative_matches_finite_difference(traj):
    scaling = CosineScale(kind="cosine", amplitude=0.25, period=72)
    c = np.array([[-0.6, -0.6], [-1.2, 0.0], [-0.6, 0.6]])

    def c_at(t):
        ref = trajectory_point(traj, t)
        s, s_dot = scale(scaling, t)
        phi, phi_dot = formation_angle(Rotation.trajectory_heading, ref, 0.0, 0.0)
        return formation_vectors(c, s, s_dot, phi, phi_dot)

    for t in TIMES:
        value, derivative = c_at(t)
        assert np.allclose(derivative, _fd(lambda u: c_at(u)[0], t), atol=1e-7)
        # the formation turns with the heading: c(t) = s R(φ) c preserves shape
        s = scale(scaling, t)[0]
        assert np.allclose(np.linalg.norm(value, axis=1), s * np.linalg.norm(c, axis=1))
