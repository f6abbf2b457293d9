"""The reference: the main leader's trajectory m(t) and the time-varying formation.

control-law.md §3 and §6. All functions are pure; t in s, positions in m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

J = np.array([[0.0, -1.0], [1.0, 0.0]])


class Rotation(str, Enum):
    """What turns the formation: the trajectory's heading, the main leader's, or nothing."""

    trajectory_heading = "trajectory_heading"
    main_leader_heading = "main_leader_heading"
    none = "none"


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


def trajectory_point(traj: Any, t: float) -> TrajectoryPoint:
    """m(t) of a trajectory spec (the fleet file's ``trajectory``: ``kind`` and its parameters)."""
    tau = t - traj.start_time
    if traj.kind == "lemniscate":
        om = 2 * math.pi / traj.period
        s, c = math.sin(om * tau), math.cos(om * tau)
        s2, c2 = math.sin(2 * om * tau), math.cos(2 * om * tau)
        # B sin ωτ cos ωτ = (B/2) sin 2ωτ
        p = (traj.center[0] + traj.a * s, traj.center[1] + 0.5 * traj.b * s2)
        v = (traj.a * om * c, traj.b * om * c2)
        a = (-traj.a * om * om * s, -2 * traj.b * om * om * s2)
    elif traj.kind == "circle":
        om = 2 * math.pi / traj.period
        ang = traj.phase + om * tau
        s, c = math.sin(ang), math.cos(ang)
        r = traj.radius
        p = (traj.center[0] + r * c, traj.center[1] + r * s)
        v = (-r * om * s, r * om * c)
        a = (-r * om * om * c, -r * om * om * s)
    elif traj.kind == "line":
        dx, dy = traj.direction
        norm = math.hypot(dx, dy)
        ux, uy = dx / norm, dy / norm
        p = (traj.start[0] + traj.speed * tau * ux, traj.start[1] + traj.speed * tau * uy)
        v = (traj.speed * ux, traj.speed * uy)
        a = (0.0, 0.0)
    else:
        raise ValueError(f"unknown trajectory kind {traj.kind!r}")
    return TrajectoryPoint(np.array(p), np.array(v), np.array(a))


def scale(scaling: Any, t: float) -> tuple[float, float]:
    """s(t) and ṡ(t) of the isotropic scaling S(t) = s(t) I (the fleet file's ``formation.scaling``)."""
    if scaling.kind == "constant":
        return scaling.value, 0.0
    if scaling.kind == "cosine":
        om = 2 * math.pi / scaling.period
        return 1 + scaling.amplitude * (1 - math.cos(om * t)), scaling.amplitude * om * math.sin(om * t)
    if scaling.kind != "piecewise_linear":
        raise ValueError(f"unknown scaling kind {scaling.kind!r}")
    times = [p[0] for p in scaling.points]
    values = [p[1] for p in scaling.points]
    if t <= times[0] or t >= times[-1] or len(times) == 1:
        return float(np.interp(t, times, values)), 0.0
    k = int(np.searchsorted(times, t, side="right")) - 1
    slope = (values[k + 1] - values[k]) / (times[k + 1] - times[k])
    return values[k] + slope * (t - times[k]), slope


def formation_angle(rotation: Rotation, ref: TrajectoryPoint, theta_n: float, w_n: float) -> tuple[float, float]:
    """φ(t) and φ̇(t) by the rotation rule, rad and rad/s (θ_n, w_n: the main leader's heading
    and turn rate)."""
    if rotation is Rotation.trajectory_heading:
        return ref.heading, ref.heading_rate
    if rotation is Rotation.main_leader_heading:
        return theta_n, w_n
    return 0.0, 0.0


def formation_vectors(c: np.ndarray, s: float, s_dot: float, phi: float, phi_dot: float) -> tuple[np.ndarray, np.ndarray]:
    """c(t) = s R(φ) c and ċ(t) = (ṡ R(φ) + φ̇ s J R(φ)) c for rows of ``c`` (E×2)."""
    cs, sn = math.cos(phi), math.sin(phi)
    rot = np.array([[cs, -sn], [sn, cs]])
    rc = c @ rot.T
    return s * rc, s_dot * rc + (phi_dot * s) * (rc @ J.T)
