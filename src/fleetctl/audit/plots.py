"""PNG plots of a recording, like the article's figures (matplotlib, Agg, no display).

``write_plots(series, d, w, folder, claims)`` writes four files:

- ``trajectories.png``: front-point paths in the plane, the reference m(t), and snapshots
  of the fleet (robots and the leaders' hull) at four instants;
- ``errors.png``: tracking error of the main leader, formation error of each secondary
  leader and containment error of each follower versus time (log scale);
- ``controls.png``: v_i, w_i and ‖u_i‖ versus time, saturated ticks marked;
- ``distances.png``: pairwise front-point distances versus time, with the line at d
  (and d + w); with more than 12 robots, each robot's nearest-neighbour distance.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.spatial import cKDTree

from fleetctl.audit.recording import Series
from fleetctl.control.geometry import hull_outline
from fleetctl.sinks.foxglove import ROLE_COLORS

PLOTS = ("trajectories.png", "errors.png", "controls.png", "distances.png")
_DPI = 120
_ALL_PAIRS_UP_TO = 12  # robots; beyond, pairs are too many lines to read


def write_plots(s: Series, d: float, w: float, folder: str | Path, claims: Any = None) -> list[Path]:
    """Write the four plots into ``folder`` (created); ``d``, ``w``: avoidance radii, m;
    ``claims``: the fleet's claims, whose tolerances the error plot draws (None: none)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    figures = (_trajectories(s), _errors(s, claims), _controls(s), _distances(s, d, w))
    paths = []
    for name, fig in zip(PLOTS, figures):
        FigureCanvasAgg(fig)
        fig.savefig(folder / name, dpi=_DPI)
        paths.append(folder / name)
    return paths


def _color(role: str) -> tuple[float, float, float]:
    return ROLE_COLORS.get(role, (0.4, 0.4, 0.4))


def _trajectories(s: Series) -> Figure:
    fig = Figure(figsize=(8, 7), layout="constrained")
    ax = fig.add_subplot()
    ax.plot(s.ref[:, 0], s.ref[:, 1], "--", color="0.3", lw=1.0, label="reference m(t)")
    for i, (rid, role) in enumerate(zip(s.ids, s.roles)):
        ax.plot(s.front[:, i, 0], s.front[:, i, 1], lw=0.8, color=_color(role), alpha=0.8)
    leaders = [i for i, r in enumerate(s.roles) if r != "follower"]
    for n, k in enumerate(np.linspace(0, len(s.t) - 1, 4).astype(int)):
        z = s.front[k]
        hull, polygon = hull_outline(z[leaders])
        closed = np.vstack([hull, hull[:1]]) if polygon else hull
        ax.plot(closed[:, 0], closed[:, 1], "-", color="0.2", lw=0.8, alpha=0.3 + 0.2 * n)
        ax.scatter(z[:, 0], z[:, 1], c=[_color(r) for r in s.roles], s=25, edgecolors="k", linewidths=0.4, zorder=3)
        ax.annotate(f"t = {s.t[k]:.1f} s", z[leaders].mean(axis=0), fontsize=8, ha="center")
    for i, rid in enumerate(s.ids):
        ax.annotate(rid, s.front[0, i], fontsize=7, xytext=(3, 3), textcoords="offset points")
    for role, name in (("main_leader", "main leader"), ("leader", "leaders"), ("follower", "followers")):
        if role in s.roles:
            ax.plot([], [], color=_color(role), label=name)
    ax.set(xlabel="x (m)", ylabel="y (m)", title="Front points in the plane, with snapshots and the leaders' hull")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return fig


def _errors(s: Series, claims: Any) -> Figure:
    fig = Figure(figsize=(9, 7), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    err = np.hypot(*(s.front - s.target).transpose(2, 0, 1))
    groups = (("main_leader", "tracking error ‖z_n − m‖"), ("leader", "formation error"),
              ("follower", "containment error ‖z_i − (W z_L)_i‖"))
    claimed = (None, None, None) if claims is None else (claims.tracking_m, claims.formation_m, claims.containment_m)
    for ax, (role, title), tolerance in zip(axes, groups, claimed):
        for i, (rid, r) in enumerate(zip(s.ids, s.roles)):
            if r == role or (role == "leader" and r == "agent"):  # a law without roles: its formation error
                ax.semilogy(s.t, np.maximum(err[:, i], 1e-12), lw=0.9, label=rid)
        if tolerance is not None:  # the fleet's own claim (none: only the hull is judged)
            ax.axhline(tolerance, color="k", ls=":", lw=0.8, label=f"claim {tolerance:g} m")
        ax.set(ylabel="m", title=title)
        ax.grid(True, which="both", alpha=0.3)
        if ax.lines:
            ax.legend(loc="upper right", fontsize=7, ncol=4)
    axes[-1].set_xlabel("t (s)")
    return fig


def _controls(s: Series) -> Figure:
    fig = Figure(figsize=(9, 8), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    speed = np.hypot(s.u[..., 0], s.u[..., 1])
    for ax, (data, label) in zip(axes, ((s.v, "v (m/s)"), (s.w, "w (rad/s)"), (speed, "‖u‖ (m/s)"))):
        for i, rid in enumerate(s.ids):
            line, = ax.plot(s.t, data[:, i], lw=0.8, label=rid)
            sat = s.saturated[:, i]
            if sat.any():
                ax.plot(s.t[sat], data[sat, i], ".", ms=1.5, color=line.get_color())
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].set_title("Controls (dots: saturated ticks)")
    axes[0].legend(loc="upper right", fontsize=7, ncol=8)
    axes[-1].set_xlabel("t (s)")
    return fig


def _distances(s: Series, d: float, w: float) -> Figure:
    fig = Figure(figsize=(9, 5), layout="constrained")
    ax = fig.add_subplot()
    n = len(s.ids)
    if n < 2:
        ax.set_title("Front-point distances: a single robot")
        return fig
    curves, labels = _pair_curves(s.front) if n <= _ALL_PAIRS_UP_TO else _nearest_curves(s.front)
    for curve in curves.T:
        ax.plot(s.t, curve, lw=0.7, alpha=0.7)
    k, p = np.unravel_index(np.argmin(curves), curves.shape)
    a, b = labels[p] if n <= _ALL_PAIRS_UP_TO else (p, labels[k, p])
    ax.plot(s.t[k], curves[k, p], "kv", label=f"min {curves[k, p]:.4f} m, {s.ids[a]}–{s.ids[b]} at {s.t[k]:.2f} s")
    ax.axhline(d, color="r", lw=1.2, label=f"d = {d:g} m")
    ax.axhline(d + w, color="r", ls=":", lw=0.9, label=f"d + w = {d + w:g} m")
    what = "every pair" if n <= _ALL_PAIRS_UP_TO else "each robot's nearest neighbour"
    top = max(3 * (d + w), 1.3 * float(np.median(curves)))
    ax.set(xlabel="t (s)", ylabel="m", title=f"Front-point distances ({what})", ylim=(0, top))
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    return fig


def _pair_curves(z: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Distance of every pair over time (T×P, m) and the pairs (i, j)."""
    r, c = np.triu_indices(z.shape[1], 1)
    gap = z[:, r] - z[:, c]
    return np.hypot(gap[..., 0], gap[..., 1]), list(zip(r, c))


def _nearest_curves(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's nearest-neighbour distance over time (T×N, m) and who it is (T×N)."""
    dist, who = np.empty(z.shape[:2]), np.empty(z.shape[:2], dtype=int)
    for k, points in enumerate(z):
        dd, ii = cKDTree(points).query(points, k=2)
        dist[k], who[k] = dd[:, 1], ii[:, 1]
    return dist, who
