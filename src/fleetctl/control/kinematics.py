"""Unicycle kinematics: front point, the decoupling matrix both ways, u → (v, w) with limits, exact arcs.

control-law.md §1. Arrays are vectorised over robots: x, y, theta, l, v, w have shape (n,),
points and velocities shape (n, 2).
"""

from __future__ import annotations

import numpy as np


def front_point(x: np.ndarray, y: np.ndarray, theta: np.ndarray, l: np.ndarray) -> np.ndarray:
    """z = [x + l cos θ, y + l sin θ], m."""
    z = np.empty(np.broadcast(x, y, theta, l).shape + (2,))
    z[..., 0] = x + l * np.cos(theta)
    z[..., 1] = y + l * np.sin(theta)
    return z


def front_velocity(v: np.ndarray, w: np.ndarray, theta: np.ndarray, l: np.ndarray) -> np.ndarray:
    """ż = A(θ) [v, w]ᵀ with A(θ) = [[cos θ, −l sin θ], [sin θ, l cos θ]] (n×2, m/s)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([v * c - l * w * s, v * s + l * w * c], axis=-1)


def unicycle_command(
    u: np.ndarray, theta: np.ndarray, l: np.ndarray, v_max: np.ndarray, w_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Map front-point velocities u (n×2, m/s) to (v m/s, w rad/s) through
    A(θ)⁻¹ = [[cos θ, sin θ], [−sin θ / l, cos θ / l]].

    The one place limits are applied (inf = none): u is scaled as a whole, so its
    direction is kept. Returns (v, w, u_applied, saturated).
    """
    c, s = np.cos(theta), np.sin(theta)
    v = c * u[:, 0] + s * u[:, 1]
    w = (c * u[:, 1] - s * u[:, 0]) / l  # = (−s u_x + c u_y) / l, bit for bit: negation is exact
    over = (np.abs(v) > v_max) | (np.abs(w) > w_max)
    if not np.count_nonzero(over):  # the usual tick: the scaling below would be k = 1, exactly
        return v, w, u, over
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.minimum(1.0, np.minimum(v_max / np.abs(v), w_max / np.abs(w)))
    k = np.nan_to_num(k, nan=1.0, posinf=1.0)
    saturated = k < 1.0
    # k's rounding may overshoot a limit by an ulp: clip that, so no one downstream has to.
    return np.clip(v * k, -v_max, v_max), np.clip(w * k, -w_max, w_max), u * k[:, None], saturated


#: Up to this many robots an array operation costs its call, not its elements: fewer calls
#: win over less arithmetic.
FEW_ROBOTS = 16


def integrate_arc(
    x: np.ndarray, y: np.ndarray, theta: np.ndarray, v: np.ndarray, w: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact unicycle motion over dt at constant (v, w): a circular arc (a segment if w = 0)."""
    turn = w * dt
    th1 = theta + turn
    small = np.abs(turn) < 1e-9
    straight = np.count_nonzero(small)
    if not straight:  # every robot turning: arcs only
        dx, dy = _arc(theta, th1, v, w)
    elif straight == np.size(small):  # every robot straight, or still
        dx, dy = _segment(theta, v, w, dt)
    elif np.size(small) <= FEW_ROBOTS:  # arcs and segments for all, each robot's picked: fewest calls
        ax, ay = _arc(theta, th1, v, np.where(small, 1.0, w))
        sx, sy = _segment(theta, v, w, dt)
        dx, dy = np.where(small, sx, ax), np.where(small, sy, ay)
    else:  # arcs, then the straight robots' segments in their place: fewest sines and cosines
        k = small.nonzero()[0]
        dx, dy = _arc(theta, th1, v, np.where(small, 1.0, w))
        dx[k], dy[k] = _segment(theta[k], v[k], w[k], dt[k] if isinstance(dt, np.ndarray) else dt)
    return x + dx, y + dy, th1


def _arc(theta: np.ndarray, th1: np.ndarray, v: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    radius = v / w  # and −v / w = −(v / w), bit for bit: negation is exact
    return radius * (np.sin(th1) - np.sin(theta)), -radius * (np.cos(th1) - np.cos(theta))


def _segment(theta: np.ndarray, v: np.ndarray, w: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The second-order series near w = 0 (avoids 0/0, keeps the arc's curvature)."""
    mid = theta + 0.5 * w * dt
    step = v * dt
    return step * np.cos(mid), step * np.sin(mid)


def wrap_angle(theta: np.ndarray | float) -> np.ndarray | float:
    """Angle in [−π, π)."""
    return (np.asarray(theta) + np.pi) % (2 * np.pi) - np.pi
