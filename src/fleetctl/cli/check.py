"""``fleetctl check``: validate a fleet file and print its plan."""

from __future__ import annotations

import sys

import click

from fleetctl.cli.options import duration_option, fleet_option, limits_option, load
from fleetctl.config import Fleet
from fleetctl.control.analysis import Plan
from fleetctl.reasons import EXIT_REFUSED
from fleetctl.session.preflight import simulate as simulate_fleet


@click.command()
@fleet_option
@limits_option
@click.option("--simulate", is_flag=True,
              help="Also run the preflight simulation from sim.initial, judged as `run` judges a lab fleet.")
@duration_option
def check(fleet_path: str, limits, simulate: bool, duration) -> None:
    """Validate a fleet file and print its plan: robots, graph, W, δ_min and C1–C5."""
    fleet, _ = load(fleet_path, limits)
    click.echo(format_plan(fleet, fleet.plan()))
    if simulate:
        # judged as `run` judges it: a fleet on lab adapters needs the limits a lab run needs
        for_lab = not (fleet.pose_source.kind == "sim" and fleet.robot_link.kind == "sim")
        verdict = simulate_fleet(fleet, duration_s=duration, for_lab=for_lab)
        click.echo("\n" + str(verdict))
        if not verdict.safe:
            sys.exit(EXIT_REFUSED)


def format_plan(fleet: Fleet, p: Plan) -> str:
    rate = (f"{fleet.rate_hz:g} Hz" if fleet.pacing == "fixed" else
            f"the mocap's frames (expected at {fleet.rate_hz:g} Hz, at most {fleet.max_rate_hz:g} Hz)")
    lines = [f"fleet {fleet.name}: {len(fleet.robots)} robots at {rate}", "", "robots:"]
    law = fleet.build_law() if fleet.law.kind != "containment" else None  # another law: its own graph
    for k, r in enumerate(fleet.robots):
        neighbours = fleet.graph.get(r.id, {}) if law is None else [law.ids[j] for j in law.listens_to(k)]
        if isinstance(neighbours, dict):
            edges = ", ".join(f"{j} c={list(c)}" if isinstance(c, tuple) else f"{j} a={c:g}" for j, c in neighbours.items())
        else:
            edges = ", ".join(neighbours)
        vmax, wmax = fleet.limit(r, "v_max"), fleet.limit(r, "w_max")  # None: unlimited
        lines.append(
            f"  {r.id:<6} {r.role.value:<12} body={r.body_key:<8} l={fleet.limit(r, 'l'):g} m"
            f"  v≤{'∞' if vmax is None else vmax} w≤{'∞' if wmax is None else wmax}  listens to: {edges or '— (trajectory)'}"
        )
    followers = [r.id for r in fleet.robots if r.role.value == "follower"]
    leaders = [r.id for r in fleet.robots if r.role.value != "follower"]
    if followers:
        lines += ["", "W = −L_F⁻¹ L_FL (rows: followers; columns: " + ", ".join(leaders) + "):"]
        for rid, row, s in zip(followers, p.W, p.row_sums):
            lines.append(f"  {rid:<6} " + "  ".join(f"{x:6.3f}" for x in row) + f"   Σ = {s:.12f}")
        lines.append(f"  W ≥ 0 and W𝟙 = 𝟙: {'yes' if p.w_valid else 'NO'}")
    lines += [
        "",
        f"desired configuration: δ_min = {p.delta_min:.4f} m at t = {p.delta_min_t:.2f} s; ‖ṁ‖ ≤ {p.m_dot_max:.3f} m/s",
        "a-priori bounds U (m/s): " + ", ".join(f"{k} {v:.2f}" for k, v in p.bounds.items()),
        "",
        "conditions:",
    ]
    lines += [f"  [{'ok' if c.holds else '--'}] {c.name}: {c.detail}" for c in p.conditions]
    lines += [f"  note: {n}" for n in p.notes]
    unplaced = [r.id for r in fleet.robots if r.id not in fleet.sim.initial]
    if unplaced:
        lines.append(f"\nnote: sim.initial has no start pose for {', '.join(unplaced)}: a dry run needs one")
    return "\n".join(lines)


# --------------------------------------------------------------------------- run
