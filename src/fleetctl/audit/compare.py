"""An experiment beside its simulation, as the article's Figures 9 and 11 set them.

``compare_sim(rec)`` simulates the recorded fleet (same config, law, limits and gate; ideal
simulated robots and mocap) from the first poses the experiment measured, for as long as
the experiment ran, and sets the two side by side tick by tick: how far each robot's front
point strayed from its simulated twin, the errors, the closest approaches and the
commands. ``write_compare_plots`` overlays them (simulation dashed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fleetctl.sinks.reading import Recording
from fleetctl.audit.recording import Series, series
from fleetctl.control.geometry import pairwise_distances
from fleetctl.records import RunInfo, TickRecord
from fleetctl.sinks.base import Sink

PLOTS = ("compare_trajectories.png", "compare_errors.png", "compare_distances.png", "compare_controls.png")


class _Collect(Sink):
    """Keeps the simulated run's per-tick arrays (the comparison needs them whole)."""

    def __init__(self):
        self.rows: dict[str, list] = {k: [] for k in ("t", "front", "pose", "err", "dmin", "v", "w")}

    def on_tick(self, rec: TickRecord) -> None:
        r = self.rows
        r["t"].append(rec.t)
        r["front"].append(rec.front.copy())
        r["pose"].append(rec.pose.copy())
        r["err"].append(np.hypot(*(rec.front - rec.target).T))
        r["dmin"].append(float(rec.distances.min()) if len(rec.distances) else math.inf)
        r["v"].append(rec.v.copy())
        r["w"].append(rec.w.copy())

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.array(v) for k, v in self.rows.items()}


@dataclass
class Comparison:
    """Experiment vs simulation from the same start. Deviations in m (front points),
    m/s and rad/s (commands); ``*_t``: when the largest one happened, s."""

    ids: tuple[str, ...]
    start: dict[str, tuple[float, float, float]]
    link_model: bool
    duration_s: float
    ticks: int
    max_deviation_m: dict[str, float]
    max_deviation_t: dict[str, float]
    final_deviation_m: dict[str, float]
    largest_robot: str
    min_distance_exp: float
    min_distance_sim: float
    max_error_diff_m: dict[str, float]
    max_v_diff: float
    max_w_diff: float
    arrays: dict = field(default_factory=dict, repr=False)

    @property
    def largest_m(self) -> float:
        return self.max_deviation_m[self.largest_robot]

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in (
            "start", "link_model", "duration_s", "ticks", "max_deviation_m", "max_deviation_t", "final_deviation_m",
            "largest_robot", "min_distance_exp", "min_distance_sim", "max_error_diff_m", "max_v_diff",
            "max_w_diff")} | {"largest_m": self.largest_m}

    def format(self) -> str:
        robots = "robots driven as the lab's links drive them" if self.link_model else "ideal robots"
        lines = [f"compared with the simulation from the recording's first measured poses ({robots}; "
                 f"{self.ticks} ticks, {self.duration_s:.2f} s):",
                 f"  largest deviation {self.largest_m * 1e3:.1f} mm ({self.largest_robot} at t = "
                 f"{self.max_deviation_t[self.largest_robot]:.2f} s)"]
        for rid in self.ids:
            lines.append(f"  {rid:<6} front point from its simulated twin: max {self.max_deviation_m[rid] * 1e3:7.1f} mm"
                         f" at t = {self.max_deviation_t[rid]:6.2f} s, final {self.final_deviation_m[rid] * 1e3:7.1f} mm;"
                         f" error differs by ≤ {self.max_error_diff_m[rid] * 1e3:.1f} mm")
        lines.append(f"  closest approach: experiment {self.min_distance_exp:.4f} m, simulation {self.min_distance_sim:.4f} m")
        lines.append(f"  commands differ by ≤ {self.max_v_diff:.3f} m/s, {self.max_w_diff:.3f} rad/s")
        return "\n".join(lines)


def first_measured_poses(rec: Recording, s: Series) -> dict[str, tuple[float, float, float]]:
    """Each robot's pose at the first tick where it was valid (wheel axis, control frame)."""
    out = {}
    for j, rid in enumerate(s.ids):
        valid = np.flatnonzero(s.pose_valid[:, j])
        if not len(valid):
            raise ValueError(f"{rid} has no valid pose in the recording: nothing to start a simulation from")
        out[rid] = tuple(float(x) for x in s.pose[valid[0], j])
    return out


def simulate_from(fleet, initial: dict, duration_s: float, link_model: bool = False) -> dict[str, np.ndarray]:
    """The fleet on the simulated adapters and clock from ``initial`` poses, ideal mocap;
    ``link_model``: robots driven as the fleet's own links say they drive them (their
    ``describe()``: the ARIA link's rate, resolution and AmigoBot ramps; session.modelled)."""
    from fleetctl.interfaces import INITIAL_POSES_KEY
    from fleetctl.session.adapters import open_adapters
    from fleetctl.clock import SimClock
    from fleetctl.session.loop import ControlLoop

    ideal = fleet.model_copy(update={
        "sim": fleet.sim.model_copy(update={"noise_m": 0, "noise_rad": 0, "loss": 0, "latency_s": 0}),
        "telemetry": fleet.telemetry.model_copy(update={"enabled": False}),
    })
    clock, collect = SimClock(), _Collect()
    source, links, _, kinds = open_adapters(ideal, clock, dry_run=True, shared={INITIAL_POSES_KEY: initial})
    if link_model:
        from fleetctl.session.adapters import describe_links
        from fleetctl.session.modelled import modelled_links

        links = modelled_links(links, describe_links(ideal), clock)
    loop = ControlLoop(ideal, source, links, clock, [collect], log_events=False)
    collect.on_start(RunInfo.of(ideal, "", kinds, True, clock.now_ns(), realtime=False))
    with source:
        for link in links.values():
            link.connect()
        loop.run(duration_s)
    return collect.arrays()


def _at_times(sim: dict[str, np.ndarray], t: np.ndarray) -> dict[str, np.ndarray]:
    """The simulation's newest tick at or before each of the times ``t``, s."""
    k = np.clip(np.searchsorted(sim["t"], t, side="right") - 1, 0, len(sim["t"]) - 1)
    return {key: rows[k] for key, rows in sim.items()}


def compare_sim(rec: Recording, s: Series | None = None) -> Comparison:
    s = s or series(rec)
    start = first_measured_poses(rec, s)
    # a lab run is set beside robots driven as its link drove them; a dry run beside its own kind
    from fleetctl.audit.recording import run_info

    lab = not run_info(rec).dry_run
    sim = simulate_from(rec.fleet, start, float(s.t[-1]), link_model=lab)
    if rec.fleet.pacing == "frames":  # the recorded ticks' times vary: set each beside the simulation then
        sim = _at_times(sim, s.t)
    n = min(len(s.t), len(sim["t"]))
    exp_front, sim_front = s.front[:n], sim["front"][:n]
    dev = np.hypot(*(exp_front - sim_front).transpose(2, 0, 1))  # T×N
    k = dev.argmax(axis=0)
    ids = s.ids
    exp_err = np.hypot(*(s.front[:n] - s.target[:n]).transpose(2, 0, 1))
    exp_dmin = np.array([pairwise_distances(z).min() if len(ids) > 1 else math.inf for z in s.front[:n]])
    max_dev = {rid: float(dev[k[j], j]) for j, rid in enumerate(ids)}
    arrays = {"t": s.t[:n], "exp_front": exp_front, "sim_front": sim_front, "exp_err": exp_err,
              "sim_err": sim["err"][:n], "exp_dmin": exp_dmin, "sim_dmin": sim["dmin"][:n],
              "exp_v": s.v[:n], "sim_v": sim["v"][:n], "exp_w": s.w[:n], "sim_w": sim["w"][:n],
              "ref": s.ref[:n, :2], "dev": dev}
    return Comparison(
        ids=ids, start=start, link_model=lab, duration_s=float(s.t[n - 1]), ticks=n,
        max_deviation_m=max_dev,
        max_deviation_t={rid: float(s.t[k[j]]) for j, rid in enumerate(ids)},
        final_deviation_m={rid: float(dev[-1, j]) for j, rid in enumerate(ids)},
        largest_robot=max(max_dev, key=max_dev.get),
        min_distance_exp=float(exp_dmin.min()), min_distance_sim=float(sim["dmin"][:n].min()),
        max_error_diff_m={rid: float(np.abs(exp_err[:, j] - sim["err"][:n, j]).max()) for j, rid in enumerate(ids)},
        max_v_diff=float(np.abs(s.v[:n] - sim["v"][:n]).max()),
        max_w_diff=float(np.abs(s.w[:n] - sim["w"][:n]).max()),
        arrays=arrays,
    )


def write_compare_plots(c: Comparison, d: float, folder: str | Path) -> list[Path]:
    """Four PNGs overlaying experiment (solid) and simulation (dashed), as Figures 9 and 11."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    colors = [f"C{j % 10}" for j in range(len(c.ids))]
    figs = [_trajectories(Figure(figsize=(7, 6)), c, colors), _errors(Figure(figsize=(8, 5)), c, colors),
            _distances(Figure(figsize=(8, 4)), c, d), _controls(Figure(figsize=(8, 6)), c, colors)]
    paths = []
    for name, fig in zip(PLOTS, figs):
        FigureCanvasAgg(fig)
        path = folder / name
        fig.savefig(path, dpi=110)
        paths.append(path)
    return paths


def _trajectories(fig, c: Comparison, colors: list[str]):
    a = c.arrays
    ax = fig.add_subplot()
    ax.plot(a["ref"][:, 0], a["ref"][:, 1], color="0.6", lw=0.8, label="m(t)")
    for j, rid in enumerate(c.ids):
        ax.plot(a["exp_front"][:, j, 0], a["exp_front"][:, j, 1], color=colors[j], lw=1.2, label=f"{rid} experiment")
        ax.plot(a["sim_front"][:, j, 0], a["sim_front"][:, j, 1], color=colors[j], lw=1.0, ls="--")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("front points: experiment (solid), simulation (dashed)")
    ax.legend(fontsize=7, loc="best")
    return fig


def _errors(fig, c: Comparison, colors: list[str]):
    a, t = c.arrays, c.arrays["t"]
    ax = fig.add_subplot()
    for j, rid in enumerate(c.ids):
        ax.semilogy(t, np.maximum(a["exp_err"][:, j], 1e-7), color=colors[j], lw=1.0, label=rid)
        ax.semilogy(t, np.maximum(a["sim_err"][:, j], 1e-7), color=colors[j], lw=0.9, ls="--")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error to target [m]")
    ax.set_title("tracking / formation / containment errors: experiment vs simulation")
    ax.legend(fontsize=7, ncol=4)
    return fig


def _distances(fig, c: Comparison, d: float):
    a, t = c.arrays, c.arrays["t"]
    ax = fig.add_subplot()
    ax.plot(t, a["exp_dmin"], color="C0", label="experiment")
    ax.plot(t, a["sim_dmin"], color="C1", ls="--", label="simulation")
    ax.axhline(d, color="k", ls=":", lw=0.8, label="d")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("closest pair [m]")
    ax.legend(fontsize=8)
    return fig


def _controls(fig, c: Comparison, colors: list[str]):
    a, t = c.arrays, c.arrays["t"]
    ax1, ax2 = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
    for j, rid in enumerate(c.ids):
        ax1.plot(t, a["exp_v"][:, j], color=colors[j], lw=0.8, label=rid)
        ax1.plot(t, a["sim_v"][:, j], color=colors[j], lw=0.8, ls="--")
        ax2.plot(t, a["exp_w"][:, j], color=colors[j], lw=0.8)
        ax2.plot(t, a["sim_w"][:, j], color=colors[j], lw=0.8, ls="--")
    ax1.set_ylabel("v [m/s]")
    ax2.set_ylabel("w [rad/s]")
    ax2.set_xlabel("t [s]")
    ax1.legend(fontsize=7, ncol=4)
    return fig
