"""``fleetctl run``: run a fleet (dry or in the lab), then print the verdict."""

from __future__ import annotations

import contextlib
import json
import shlex
import signal
import sys

import click
import structlog

from fleetctl.cli.console import Console
from fleetctl.cli.options import (
    default_path,
    duration_option,
    fixed_rate_only,
    fleet_option,
    limits_option,
    load,
    parse_address,
)
from fleetctl.cli.progress import EventTable, Progress
from fleetctl.cli.verdict import format_verdict
from fleetctl.config import Adapter, Fleet
from fleetctl.reasons import EXIT_CLAIM, EXIT_OK, End
from fleetctl.session.preflight import PreflightRefused, check_limits
from fleetctl.sinks.schemas import json_value

log = structlog.get_logger(__name__)


@click.command()
@fleet_option
@click.option("--dry-run", is_flag=True, help="Simulated poses and robots (no hardware).")
@duration_option
@click.option("--realtime", is_flag=True, help="Pace a dry run against the wall clock (its robots need limits).")
@click.option("--record", "record_path", type=click.Path(dir_okay=False), default=None,
              help="MCAP file (default: logs/<UTC time>.mcap).")
@click.option("--no-record", is_flag=True, help="Do not record.")
@click.option("--poses-from", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Take the poses from a recording (open loop), through the replay pose source.")
@limits_option
@click.option("--force", is_flag=True, help="Run even if the preflight refuses (recorded as a warning).")
@click.option("--agents", is_flag=True, help="With --dry-run: one agent process per robot, a world and a recorder over Zenoh, in lock-step "
                   "(with --realtime: on the wall clock).")
@click.option("--live", metavar="[HOST:]PORT", type=parse_address, is_flag=False, flag_value="127.0.0.1:8765",
              expose_value=False, callback=lambda ctx, _, value: ctx.meta.update(live=value),
              help="Serve the run to Foxglove (WebSocket; default 127.0.0.1:8765, loopback only).")
@click.option("--json", "as_json", is_flag=True, help="Print the verdict as JSON.")
def run(fleet_path, dry_run, duration, realtime, record_path, no_record, poses_from, limits, force, as_json, agents=False) -> None:
    """Run a fleet, then print the verdict of control-law.md §7."""
    from fleetctl.session.run import run_fleet
    from fleetctl.sinks.recorder import Recorder

    if poses_from and not dry_run:
        raise click.UsageError("--poses-from drives the law open loop from a recording: it needs --dry-run")
    fleet, text = load(fleet_path, limits)
    live = click.get_current_context().meta.get("live")
    record = None if no_record else record_path or default_path()
    sinks = [Recorder(record, live=live)] if record or live else []  # one writer process for both
    duration = duration if duration is not None else fleet.duration_s
    if agents:
        from fleetctl.cli.agents import run_distributed

        if not dry_run:
            raise click.UsageError("--agents runs a distributed dry run: it needs --dry-run (in the lab, start `fleetctl agent` per robot)")
        fixed_rate_only(fleet, "--agents")
        if realtime:
            with _naming_the_fix(fleet_path, ["--dry-run", "--realtime", "--agents"], simulated=True):
                forced = check_limits(fleet, force)
            if forced is not None:  # the agents' recorder takes no event from here: said and logged
                click.echo(str(forced), err=True)
                log.warning("preflight_forced", findings=forced.findings)
        return run_distributed(fleet_path, fleet, text, duration=duration, as_json=as_json, limits=limits,
                               record_path=None if no_record else (record_path or default_path()), realtime=realtime)
    table = EventTable()
    # keys are read only from a terminal, and only while the wall clock paces the run
    console = Console(enabled=realtime or not dry_run)
    sinks += [table, console, Progress(duration, keys=console.keys)]
    poses = Adapter(kind="replay", settings={"path": poses_from}) if poses_from else None
    with console, _naming_the_fix(fleet_path, ["--dry-run", "--realtime"], simulated=dry_run and realtime):
        result = run_fleet(
            fleet, text, dry_run=dry_run, realtime=realtime, duration_s=duration, sinks=sinks, poses=poses,
            force=force, say=lambda line: click.echo(line, err=True),
            on_loop=lambda loop: console.attach(loop.commands),
        )
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # every robot is stopped: let the verdict print
    try:
        _report(fleet, result, table, as_json)
    finally:
        signal.signal(signal.SIGINT, previous)
    status = result.ending.end.exit_status
    sys.exit(status if status is not None else EXIT_OK if result.verdict.ok else EXIT_CLAIM)


#: Limits that the fix of a refused real-time dry run names (m/s, rad/s): sim8 holds every
#: claim at them. Simulated robots take any; a lab's are what its robots can do.
EXAMPLE_LIMITS = ("0.5", "2.0")


@contextlib.contextmanager
def _naming_the_fix(fleet_path: str, flags: list[str], *, simulated: bool):
    """A refusal of simulated robots for want of limits ends with the command that sets them."""
    try:
        yield
    except PreflightRefused as exc:
        if simulated and exc.verdict.unlimited:
            command = shlex.join(["fleetctl", "run", "--fleet", fleet_path, *flags, "--limits", *EXAMPLE_LIMITS])
            exc.verdict.notes.append(f"fix: {command} (m/s, rad/s; or set limits: in {fleet_path})")
        raise


def _report(fleet: Fleet, result, table: EventTable, as_json: bool) -> None:
    """The verdict, the safety events and where the run was recorded."""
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
