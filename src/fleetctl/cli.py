"""The ``fleetctl`` command line.

Exit status: 0 success (every claim holds), 1 a runtime error, 2 a bad fleet file or
usage, 3 the run finished but a claim of the verdict failed, 4 the preflight refused the
run (or ``check --simulate`` found it unsafe), 5 the safety layer ended the run (a
``stop_all`` policy or an ``all`` e-stop), 130 stopped by the operator.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import time
from pathlib import Path

import click
import structlog

from fleetctl import __version__
from fleetctl.analysis import Plan, plan
from fleetctl.config import Adapter, Fleet, load_fleet_with_source
from fleetctl.errors import (
    EXIT_CLAIM,
    EXIT_CONFIG,
    EXIT_ERROR,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_SAFETY,
    ConfigError,
)
from fleetctl.metrics import Verdict
from fleetctl.records import json_value
from fleetctl.preflight import PreflightRefused
from fleetctl.runtime import RunAborted
from fleetctl.preflight import simulate as simulate_fleet



def _default_fleet() -> str:
    """config/sim8.yaml in the current folder, else the one beside this package's source."""
    here = Path("config/sim8.yaml")
    return str(here if here.exists() else Path(__file__).resolve().parents[2] / "config" / "sim8.yaml")


def _configure_logging(json_logs: bool, verbose: bool) -> None:
    renderer = structlog.processors.JSONRenderer() if json_logs else structlog.dev.ConsoleRenderer(colors=False)
    structlog.configure(
        processors=[structlog.processors.add_log_level, structlog.processors.TimeStamper(fmt="iso"), renderer],
        wrapper_class=structlog.make_filtering_bound_logger(logging.DEBUG if verbose else logging.WARNING),
        logger_factory=structlog.PrintLoggerFactory(sys.stderr),
    )


class _Cli(click.Group):
    """Fails in one line: a FleetError prints its type and message, no traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except ConfigError as exc:
            for problem in exc.problems:
                click.echo(f"error: {problem}", err=True)
            ctx.exit(EXIT_CONFIG)
        except PreflightRefused as exc:
            click.echo(str(exc.verdict), err=True)
            click.echo("refused: fix the fleet or the robots' start, or run with --force", err=True)
            ctx.exit(EXIT_REFUSED)
        except RunAborted as exc:
            click.echo(f"error: {exc}", err=True)
            ctx.exit(EXIT_INTERRUPTED if _by_operator(exc.reason) else EXIT_ERROR)
        except (click.exceptions.Exit, click.ClickException, click.Abort):
            raise
        except Exception as exc:  # FleetError and the unexpected alike: one line, unless --debug
            if ctx.obj and ctx.obj.get("debug"):
                raise
            click.echo(f"error: {type(exc).__name__}: {exc}", err=True)
            ctx.exit(EXIT_ERROR)


def _by_operator(reason: str) -> bool:
    return reason in ("SIGINT", "SIGTERM", "interrupted") or reason.startswith("operator stop")


@click.group(cls=_Cli)
@click.version_option(__version__, prog_name="fleetctl")
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@click.option("--verbose", "-v", is_flag=True, help="Log events as they happen.")
@click.option("--log-json", is_flag=True, help="Log as JSON lines.")
@click.pass_context
def main(ctx: click.Context, debug: bool, verbose: bool, log_json: bool) -> None:
    """Run a decentralized containment law on a fleet of differential-drive robots."""
    ctx.obj = {"debug": debug}
    _configure_logging(log_json, verbose)


fleet_option = click.option(
    "--fleet", "fleet_path", default=_default_fleet, show_default="config/sim8.yaml",
    type=click.Path(dir_okay=False), help="Fleet file (YAML).",
)
limits_option = click.option(
    "--limits", nargs=2, type=click.FloatRange(min=0, min_open=True), default=None, metavar="V_MAX W_MAX",
    help="Override every robot's limits: m/s and rad/s (> 0).",
)
duration_option = click.option(
    "--duration", type=click.FloatRange(min=0, min_open=True), default=None,
    help="Seconds (default: the fleet's duration_s).",
)


def _load(path: str, limits) -> tuple[Fleet, str]:
    from fleetctl.runtime import with_limits

    fleet, text = load_fleet_with_source(path)
    return (with_limits(fleet, *limits) if limits else fleet), text


# --------------------------------------------------------------------------- check


@main.command()
@fleet_option
@limits_option
@click.option("--simulate", is_flag=True, help="Also run the preflight simulation from sim.initial.")
@duration_option
def check(fleet_path: str, limits, simulate: bool, duration) -> None:
    """Validate a fleet file and print its plan: robots, graph, W, δ_min and C1–C5."""
    fleet, _ = _load(fleet_path, limits)
    click.echo(format_plan(fleet, plan(fleet)))
    if simulate:
        verdict = simulate_fleet(fleet, duration_s=duration)
        click.echo("\n" + str(verdict))
        if not verdict.safe:
            sys.exit(EXIT_REFUSED)


def format_plan(fleet: Fleet, p: Plan) -> str:
    lines = [f"fleet {fleet.name}: {len(fleet.robots)} robots at {fleet.rate_hz:g} Hz", "", "robots:"]
    for r in fleet.robots:
        neighbours = fleet.graph.get(r.id, {})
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
    unplaced = [r.id for r in fleet.robots if r.id not in fleet.sim.initial]
    if unplaced:
        lines.append(f"\nnote: sim.initial has no start pose for {', '.join(unplaced)}: a dry run needs one")
    return "\n".join(lines)


# --------------------------------------------------------------------------- run


class _Progress:
    """At most one line a second on stderr (rewritten in place on a terminal)."""

    def __init__(self, duration: float | None):
        self.duration = duration
        self.tty = sys.stderr.isatty()
        self._next = time.monotonic() + 1.0

    def on_tick(self, rec) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + 1.0
        total = f"/{self.duration:g}" if self.duration else ""
        text = f"t = {rec.t:7.2f}{total} s  tick {rec.tick}"
        click.echo(f"\r{text}" if self.tty else text, err=True, nl=not self.tty)

    def on_stop(self, reason: str) -> None:
        if self.tty:
            click.echo("", err=True)


@main.command()
@fleet_option
@click.option("--dry-run", is_flag=True, help="Simulated poses and robots (no hardware).")
@duration_option
@click.option("--realtime", is_flag=True, help="Pace a dry run against the wall clock.")
@click.option("--record", "record_path", type=click.Path(dir_okay=False), default=None,
              help="MCAP file (default: logs/<UTC time>.mcap).")
@click.option("--no-record", is_flag=True, help="Do not record.")
@click.option("--poses-from", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Take the poses from a recording (open loop), through the replay pose source.")
@limits_option
@click.option("--force", is_flag=True, help="Run even if the preflight refuses (recorded as a warning).")
@click.option("--json", "as_json", is_flag=True, help="Print the verdict as JSON.")
def run(fleet_path, dry_run, duration, realtime, record_path, no_record, poses_from, limits, force, as_json) -> None:
    """Run a fleet, then print the verdict of control-law.md §7."""
    from fleetctl.recording import Recorder, default_path
    from fleetctl.runtime import run_fleet

    if poses_from and not dry_run:
        raise click.UsageError("--poses-from drives the law open loop from a recording: it needs --dry-run")
    fleet, text = _load(fleet_path, limits)
    sinks = [] if no_record else [Recorder(record_path or default_path())]
    duration = duration if duration is not None else fleet.duration_s
    sinks.append(_Progress(duration))
    poses = Adapter(kind="replay", settings={"path": poses_from}) if poses_from else None
    result = run_fleet(
        fleet, text, dry_run=dry_run, realtime=realtime, duration_s=duration, sinks=sinks, poses=poses, force=force
    )
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # every robot is stopped: let the verdict print
    v = result.verdict
    if as_json:
        out = v.to_dict() | {"reason": result.reason, "record": str(result.record_path) if result.record_path else None}
        click.echo(json.dumps(out, indent=2, default=json_value))
    else:
        click.echo(format_verdict(fleet, v, result.reason))
        if result.record_path:
            click.echo(f"recorded to {result.record_path}")
    if _by_operator(result.reason):
        sys.exit(EXIT_INTERRUPTED)
    if result.reason.startswith("safety:"):
        sys.exit(EXIT_SAFETY)
    sys.exit(EXIT_OK if v.ok else EXIT_CLAIM)


def format_verdict(fleet: Fleet, v: Verdict, reason: str) -> str:
    lines = [
        f"{fleet.name}: {v.duration_s:.2f} s, {v.ticks} ticks ({reason})",
        f"  tracking error (main leader)   final {v.tracking_final:.2e} m, max after transient {v.tracking_max_after:.2e} m",
    ]
    for rid in v.formation_final:
        lines.append(
            f"  formation error {rid:<14} final {v.formation_final[rid]:.2e} m, max after transient {v.formation_max_after[rid]:.2e} m"
        )
    if v.followers_inside_since:
        lines.append(f"  containment error              final {v.containment_final:.2e} m, max after transient {v.containment_max_after:.2e} m")
        for rid, since in v.followers_inside_since.items():
            state = f"inside since {since:.2f} s" if since is not None else "OUTSIDE at the end"
            lines.append(f"  follower {rid:<21} {state}")
    lines += [
        f"  minimum distance               {v.min_distance:.4f} m at t = {v.min_distance_t:.2f} s ({v.min_distance_pair[0]}–{v.min_distance_pair[1]})",
        f"  largest ‖u‖, |v|, |w|          {v.max_u:.2f} m/s, {v.max_v:.2f} m/s, {v.max_w:.2f} rad/s",
        f"  loop lateness p50/p99/max      {v.lateness_p50_ms:.3f} / {v.lateness_p99_ms:.3f} / {v.lateness_max_ms:.3f} ms;"
        f" compute p50/p99 {v.compute_p50_ms:.3f} / {v.compute_p99_ms:.3f} ms",
    ]
    saturated = {k: s for k, s in v.saturated_s.items() if s > 0}
    if saturated:
        lines.append("  saturated                      " + ", ".join(f"{k} {s:.2f} s" for k, s in saturated.items()))
    lines.append("claims:")
    lines += [f"  [{'ok' if c.holds else 'FAIL'}] {c.name}: {c.detail}" for c in v.claims]
    lines.append("verdict: " + ("every claim holds" if v.ok else "a claim FAILED"))
    return "\n".join(lines)


from fleetctl.replay_cli import replay as _replay  # noqa: E402 - registered last, beside the other commands
main.add_command(_replay)
