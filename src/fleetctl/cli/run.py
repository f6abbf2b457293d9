"""``fleetctl run``: run a fleet (dry or in the lab), then print the verdict."""

from __future__ import annotations

import json
import signal
import sys

import click

from fleetctl.cli.options import duration_option, fleet_option, limits_option, load
from fleetctl.config import Adapter, Fleet
from fleetctl.reasons import EXIT_CLAIM, EXIT_OK, End
from fleetctl.sinks.console import Console
from fleetctl.sinks.progress import EventTable, Holds, Progress
from fleetctl.sinks.state import json_value
from fleetctl.sinks.verdict import Verdict


def _live_address(text: str) -> tuple[str, int]:
    from fleetctl.sinks.live import parse_address

    return parse_address(text)


@click.command()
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
@click.option("--agents", is_flag=True, help="With --dry-run: one agent process per robot, a world and a recorder over Zenoh.")
@click.option("--live", metavar="[HOST:]PORT", type=_live_address, is_flag=False, flag_value="127.0.0.1:8765",
              expose_value=False, callback=lambda ctx, _, value: ctx.meta.update(live=value),
              help="Serve the run to Foxglove (WebSocket; default 127.0.0.1:8765, loopback only).")
@click.option("--json", "as_json", is_flag=True, help="Print the verdict as JSON.")
def run(fleet_path, dry_run, duration, realtime, record_path, no_record, poses_from, limits, force, as_json, agents=False) -> None:
    """Run a fleet, then print the verdict of control-law.md §7."""
    from fleetctl.session.run import run_fleet
    from fleetctl.sinks.recorder import Recorder, default_path

    if poses_from and not dry_run:
        raise click.UsageError("--poses-from drives the law open loop from a recording: it needs --dry-run")
    fleet, text = load(fleet_path, limits)
    sinks = [] if no_record else [Recorder(record_path or default_path())]
    if live := click.get_current_context().meta.get("live"):
        from fleetctl.sinks.live import LiveView

        sinks.append(LiveView(*live))
    duration = duration if duration is not None else fleet.duration_s
    if agents:
        from fleetctl.cli.agents import run_distributed

        if not dry_run:
            raise click.UsageError("--agents runs a distributed dry run: it needs --dry-run (in the lab, start `fleetctl agent` per robot)")
        return run_distributed(fleet_path, fleet, text, duration=duration, as_json=as_json,
                               record_path=None if no_record else (record_path or default_path()))
    holds, table = Holds(), EventTable()
    # keys are read only from a terminal, and only while the wall clock paces the run
    console = Console(holds, enabled=realtime or not dry_run)
    sinks += [holds, table, console, Progress(duration, holds, keys=console.keys)]
    poses = Adapter(kind="replay", settings={"path": poses_from}) if poses_from else None
    with console:
        result = run_fleet(
            fleet, text, dry_run=dry_run, realtime=realtime, duration_s=duration, sinks=sinks, poses=poses,
            force=force, say=lambda line: click.echo(line, err=True), on_loop=console.attach,
        )
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # every robot is stopped: let the verdict print
    v = result.verdict
    by_operator = result.ending.end is End.OPERATOR
    if as_json:
        record = str(result.record_path) if result.record_path else None
        out = v.to_dict() | {"reason": str(result.ending), "end": result.ending.end.value, "record": record,
                             "partial": result.ending.end is not End.DURATION}
        click.echo(json.dumps(out, indent=2, default=json_value))
    else:
        if by_operator:
            click.echo(f"stopped by the operator at t = {v.duration_s:.2f} s ({result.ending.detail or 'stop'}); "
                       "every robot commanded to stop")
        click.echo(format_verdict(fleet, v, str(result.ending), partial=result.ending.end is not End.DURATION))
        click.echo(table.format())
        if result.record_path:
            click.echo(f"recorded to {result.record_path}")
    status = result.ending.end.exit_status
    sys.exit(status if status is not None else EXIT_OK if v.ok else EXIT_CLAIM)


def format_verdict(fleet: Fleet, v: Verdict, reason: str, partial: bool = False) -> str:
    """The verdict as the operator reads it; ``partial``: the run ended before its
    duration, so its figures are those of the part that ran."""
    lines = [
        f"{fleet.name}: {v.duration_s:.2f} s, {v.ticks} ticks ({reason})"
        + ("; PARTIAL run: the figures below cover only what ran" if partial else ""),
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
    failed = [c.name for c in v.claims if not c.holds]
    verdict = "every claim holds" if v.ok else "a claim FAILED (" + ", ".join(failed) + ")"
    lines.append(("verdict of the partial run: " if partial else "verdict: ") + verdict)
    return "\n".join(lines)
