"""The reference: the main leader's trajectory m(t) and the time-varying formation.

control-law.md §3 and §6. All functions are pure; t in s, positions in m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetctl.config import (
    Circle,
    ConstantScale,
    CosineScale,
    Formation,
    Lemniscate,
    Line,
    PiecewiseLinearScale,
    Rotation,
)

J = np.array([[0.0, -1.0], [1.0, 0.0]])


@dataclass(frozen=True, slots=True)
class TrajectoryPoint:
    """m(t), ṁ(t), m̈(t): m, m/s, m/s²."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray

    @property
    def heading(self) -> float:
        """φ = atan2(ṁ_y, ṁ_x), rad."""
        return math.atan2(self.v[1], self.v[0])

    @property
    def heading_rate(self) -> float:
        """φ̇ = (ṁ_x m̈_y − ṁ_y m̈_x) / ‖ṁ‖², rad/s (A2: ‖ṁ‖ > 0)."""
        vx, vy = self.v
        return (vx * self.a[1] - vy * self.a[0]) / (vx * vx + vy * vy)


def trajectory_point(traj: Lemniscate | Circle | Line, t: float) -> TrajectoryPoint:
    tau = t - traj.start_time
    if isinstance(traj, Lemniscate):
        om = 2 * math.pi / traj.period
        s, c = math.sin(om * tau), math.cos(om * tau)
        s2, c2 = math.sin(2 * om * tau), math.cos(2 * om * tau)
        # B sin ωτ cos ωτ = (B/2) sin 2ωτ
        p = (traj.center[0] + traj.a * s, traj.center[1] + 0.5 * traj.b * s2)
        v = (traj.a * om * c, traj.b * om * c2)
        a = (-traj.a * om * om * s, -2 * traj.b * om * om * s2)
    elif isinstance(traj, Circle):
        om = 2 * math.pi / traj.period
        ang = traj.phase + om * tau
        s, c = math.sin(ang), math.cos(ang)
        r = traj.radius
        p = (traj.center[0] + r * c, traj.center[1] + r * s)
        v = (-r * om * s, r * om * c)
        a = (-r * om * om * c, -r * om * om * s)
    else:
        dx, dy = traj.direction
        norm = math.hypot(dx, dy)
        ux, uy = dx / norm, dy / norm
        p = (traj.start[0] + traj.speed * tau * ux, traj.start[1] + traj.speed * tau * uy)
        v = (traj.speed * ux, traj.speed * uy)
        a = (0.0, 0.0)
    return TrajectoryPoint(np.array(p), np.array(v), np.array(a))


def scale(scaling, t: float) -> tuple[float, float]:
    """s(t) and ṡ(t) of the isotropic scaling S(t) = s(t) I."""
    if isinstance(scaling, ConstantScale):
        return scaling.value, 0.0
    if isinstance(scaling, CosineScale):
        om = 2 * math.pi / scaling.period
        return 1 + scaling.amplitude * (1 - math.cos(om * t)), scaling.amplitude * om * math.sin(om * t)
    if not isinstance(scaling, PiecewiseLinearScale):
        raise TypeError(f"unknown scaling {scaling!r}")
    times = [p[0] for p in scaling.points]
    values = [p[1] for p in scaling.points]
    if t <= times[0] or t >= times[-1] or len(times) == 1:
        return float(np.interp(t, times, values)), 0.0
    k = int(np.searchsorted(times, t, side="right")) - 1
    slope = (values[k + 1] - values[k]) / (times[k + 1] - times[k])
    return values[k] + slope * (t - times[k]), slope


def formation_angle(formation: Formation, ref: TrajectoryPoint, theta_n: float, w_n: float) -> tuple[float, float]:
    """φ(t) and φ̇(t) by the configured rotation rule, rad and rad/s."""
    if formation.rotation is Rotation.trajectory_heading:
        return ref.heading, ref.heading_rate
    if formation.rotation is Rotation.main_leader_heading:
        return theta_n, w_n
    return 0.0, 0.0


def formation_vectors(c: np.ndarray, s: float, s_dot: float, phi: float, phi_dot: float) -> tuple[np.ndarray, np.ndarray]:
    """c(t) = s R(φ) c and ċ(t) = (ṡ R(φ) + φ̇ s J R(φ)) c for rows of ``c`` (E×2)."""
    cs, sn = math.cos(phi), math.sin(phi)
    rot = np.array([[cs, -sn], [sn, cs]])
    rc = c @ rot.T
    return s * rc, s_dot * rc + (phi_dot * s) * (rc @ J.T)
