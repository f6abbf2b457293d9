"""The distributed run's commands: ``agent``, ``world``, ``poses``, ``record``, ``watch``,
``start`` and ``stop``, and the hand-off of ``run --dry-run --agents`` (docs/distributed.md)."""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path

import click

from fleetctl.cli.options import default_path, duration_option, fixed_rate_only, fleet_option, limits_option, load
from fleetctl.reasons import EXIT_CLAIM, EXIT_ERROR, EXIT_INTERRUPTED, EXIT_OK, Ending
from fleetctl.session.run import operator_stop

connect_option = click.option(
    "--connect", multiple=True, metavar="ENDPOINT",
    help="Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447; default: the fleet's telemetry.",
)


def _exit(ending: Ending) -> None:
    status = ending.end.exit_status
    sys.exit(EXIT_OK if status is None else status)


@click.command()
@fleet_option
@click.option("--robot", "robot_id", required=True, help="The robot this agent drives (its id in the fleet file).")
@connect_option
@duration_option
@click.option("--poses", "poses_from", type=click.Choice(["topic", "source"]), default="topic", show_default=True,
              help="topic: <prefix>/pose/<id> (from `fleetctl poses` or `fleetctl world`); "
                   "source: the fleet's pose source itself (Motive's multicast).")
@click.option("--dry-run", is_flag=True, help="Drive the robot of `fleetctl world` instead of the fleet's link.")
@click.option("--lockstep", is_flag=True,
              help="With --dry-run: tick when the tick's frame and broadcasts are in, on the tick's own time "
                   "(`fleetctl world --lockstep`).")
@click.option("--broadcast-delay-ms", type=click.FloatRange(min=0), default=0.0, help="Inject a delay into every broadcast, ms.")
@click.option("--broadcast-loss", type=click.FloatRange(0, 1), default=0.0, help="Drop this fraction of the broadcasts.")
@click.option("--seed", type=int, default=None, help="Seed of the injected loss.")
@click.option("--wait-start", type=click.FloatRange(min=0), default=None,
              help="Give up if no <prefix>/start arrives within this many seconds (default: wait).")
@limits_option
def agent(fleet_path, robot_id, connect, duration, poses_from, dry_run, lockstep, broadcast_delay_ms, broadcast_loss,
          seed, wait_start, limits) -> None:
    """One robot's law, safety gate and link; hears only its neighbours and what it senses."""
    from fleetctl.agents.agent import Agent
    from fleetctl.agents.links import Faults, open_own_link, open_pose_source
    from fleetctl.agents.net import open_session
    from fleetctl.clock import MonotonicClock

    if lockstep and not dry_run:
        raise click.UsageError("--lockstep paces a simulated world: it needs --dry-run")
    if lockstep and (broadcast_delay_ms or broadcast_loss):
        raise click.UsageError("broadcast delay and loss are faults of the wall clock: a lock-step agent has none")
    fleet, _ = load(fleet_path, limits)
    fixed_rate_only(fleet, "fleetctl agent")
    # CPython's default GIL switch interval: the agent's other threads are Zenoh's callbacks,
    # each a short binary decode, so forcing a switch every 0.5 ms would cost CPU, not lateness.
    clock = MonotonicClock()
    session = open_session(fleet.telemetry, connect)
    try:
        link = None if dry_run else open_own_link(fleet, robot_id, clock)  # None: the world's robot
        source = open_pose_source(fleet, clock) if poses_from == "source" else None
        faults = Faults(broadcast_delay_ms * 1e-3, broadcast_loss, seed)
        a = Agent(fleet, robot_id, session, link=link, source=source, faults=faults, clock=clock, lockstep=lockstep)
        with operator_stop(a.commands.stop):
            a.open()
            try:
                ending = a.run(duration if duration is not None else fleet.duration_s, wait_start_s=wait_start)
            finally:
                a.close()
    finally:
        session.close()
    _exit(ending)


@click.command()
@fleet_option
@connect_option
@click.option("--watchdog", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Stop a robot whose commands stop for this long, s (default: telemetry.watchdog_s).")
@click.option("--lockstep", is_flag=True,
              help="Move the robots once every agent has answered the tick, on a simulated clock (not the wall clock).")
def world(fleet_path, connect, watchdog, lockstep) -> None:
    """Simulated robots for a distributed dry run: commands in, poses out, over Zenoh."""
    from fleetctl.agents.net import open_session
    from fleetctl.agents.world import World

    fleet, _ = load(fleet_path, None)
    session = open_session(fleet.telemetry, connect)
    try:
        w = World(fleet, session, watchdog, lockstep=lockstep)
        with operator_stop(lambda request: w.request_stop(request.ending)):
            w.open()
            try:
                w.run()
            finally:
                w.close()
    finally:
        session.close()


@click.command()
@fleet_option
@connect_option
def poses(fleet_path, connect) -> None:
    """One pose-source reader (NatNet in the lab) publishing every robot's pose on Zenoh."""
    from fleetctl.agents.links import open_pose_source
    from fleetctl.agents.net import open_session
    from fleetctl.agents.wire import Keys
    from fleetctl.agents.world import PosePublisher
    from fleetctl.clock import MonotonicClock
    from fleetctl.sinks.telemetry import fleet_prefix

    fleet, _ = load(fleet_path, None)
    clock = MonotonicClock()
    stop: list[Ending] = []
    session = open_session(fleet.telemetry, connect)
    try:
        source = open_pose_source(fleet, clock)
        pub = PosePublisher(fleet, session, Keys(fleet_prefix(fleet.telemetry, fleet.name)))
        period = round(1e9 / fleet.rate_hz)
        with operator_stop(lambda request: (stop.append(request.ending), clock.interrupt())):
            source.start()
            try:
                last, deadline = None, clock.now_ns()
                while not stop:
                    frame = source.latest()
                    if frame.frame_number != last:  # each new frame once
                        last = frame.frame_number
                        pub.publish(frame, clock.now_ns())
                    deadline += period
                    clock.sleep_until(deadline)
            finally:
                source.close()
                pub.close()
    finally:
        session.close()


@click.command()
@fleet_option
@connect_option
@click.option("--out", "out_path", type=click.Path(dir_okay=False), default=None,
              help="MCAP file (default: logs/<UTC time>.mcap).")
@click.option("--idle", type=click.FloatRange(min=0, min_open=True), default=5.0, show_default=True,
              help="End once no tick has arrived for this long, s.")
@click.option("--dry-run", is_flag=True, help="The poses come from `fleetctl world`: record the robots' true poses.")
@limits_option
def record(fleet_path, connect, out_path, idle, dry_run, limits) -> None:
    """Record a distributed run: every agent's rows, broadcasts, delays and events, as one MCAP."""
    from fleetctl.agents.collector import Collector
    from fleetctl.agents.net import open_session
    from fleetctl.sinks.recorder import Recorder

    fleet, text = load(fleet_path, limits)
    done = threading.Event()
    session = open_session(fleet.telemetry, connect)
    try:
        c = Collector(fleet, text, session, [Recorder(out_path or default_path(), when_full="wait")], dry_run=dry_run)
        with operator_stop(lambda _request: done.set()):
            c.open()
            try:
                c.run(done, idle_s=idle)
            finally:
                c.close()
    finally:
        session.close()


@click.command()
@fleet_option
@connect_option
@click.option("--rate", type=click.FloatRange(min=0.5, max=30), default=4.0, show_default=True, help="Refresh rate, Hz.")
@click.option("--once", is_flag=True, help="Print one view after --for seconds and exit (scripts, tests).")
@click.option("--for", "for_s", type=click.FloatRange(min=0), default=1.0, show_default=True,
              help="With --once: how long to listen first, s.")
def watch(fleet_path, connect, rate, once, for_s) -> None:
    """A live view of a run (central or distributed) from any machine reaching its Zenoh endpoint."""
    from fleetctl.agents.net import open_session
    from fleetctl.agents.watch import Watcher, live

    fleet, _ = load(fleet_path, None)
    session = open_session(fleet.telemetry, connect)
    try:
        w = Watcher(fleet, session)
        w.open()
        try:
            live(w, rate, once=once, for_s=for_s)
        finally:
            w.close()
    finally:
        session.close()


@click.command()
@fleet_option
@connect_option
@click.option("--wait", "wait_s", type=click.FloatRange(min=0), default=None,
              help="Give up if the agents are not all up within this many seconds (default: wait).")
@click.option("--lead", "lead_s", type=click.FloatRange(min=0.1), default=0.5, show_default=True,
              help="The start instant this far ahead of the put, s (every agent ticks on the same grid).")
def start(fleet_path, connect, wait_s, lead_s) -> None:
    """Start a lab's agents together: once every robot's agent is up, put <prefix>/start."""
    from fleetctl.agents.launch import start_lab_agents
    from fleetctl.agents.net import open_session
    from fleetctl.agents.wire import Keys
    from fleetctl.sinks.telemetry import fleet_prefix

    fleet, _ = load(fleet_path, None)
    keys = Keys(fleet_prefix(fleet.telemetry, fleet.name))
    session = open_session(fleet.telemetry, connect)
    interrupted = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: interrupted.set())
    try:
        t0_ns = start_lab_agents(session, keys, [r.id for r in fleet.robots], wait_s=wait_s, lead_s=lead_s,
                                 say=lambda line: click.echo(line, err=True), interrupted=interrupted)
    finally:
        signal.signal(signal.SIGINT, previous)
        session.close()
    if t0_ns is None:
        click.echo("not started: " + ("interrupted" if interrupted.is_set() else f"the agents were not all up in {wait_s:g} s"),
                   err=True)
        sys.exit(EXIT_INTERRUPTED if interrupted.is_set() else EXIT_ERROR)
    click.echo(f"started {len(fleet.robots)} agents at {t0_ns} (wall ns, {lead_s:g} s after the put)")
    click.echo(f"to stop every robot: fleetctl stop --fleet {fleet_path}" + "".join(f" --connect {c}" for c in connect))


@click.command()
@fleet_option
@connect_option
@click.option("--reason", default="operator", show_default=True, help="Recorded with the stop (UTF-8, ≤ 4 KB).")
def stop(fleet_path, connect, reason) -> None:
    """Stop every robot of a run, central or distributed: put <prefix>/cmd/stop."""
    from fleetctl.agents.net import open_session
    from fleetctl.agents.wire import Keys
    from fleetctl.sinks.telemetry import fleet_prefix

    fleet, _ = load(fleet_path, None)
    session = open_session(fleet.telemetry, connect)
    try:
        session.put(Keys(fleet_prefix(fleet.telemetry, fleet.name)).stop, reason.encode()[:4096])
        time.sleep(0.2)  # let the put leave before the session closes
    finally:
        session.close()
    click.echo("stop put on every robot of " + fleet.name)


COMMANDS = (agent, world, poses, record, watch, start, stop)


def run_distributed(fleet_path: str, fleet, text: str, *, duration: float, record_path, as_json: bool,
                    limits: tuple[float, float] | None = None, realtime: bool = False) -> None:
    """``run --dry-run --agents``: the same verdict as a central run, from the recording
    (lock-step; ``realtime``: the agents on the wall clock)."""
    import json

    from fleetctl.agents.launch import cleanup, run_agents
    from fleetctl.sinks.reading import RecordingError, read_recording
    from fleetctl.audit.report import verdict
    from fleetctl.cli.verdict import format_verdict
    from fleetctl.sinks.schemas import json_value

    if fleet.followers == "exact":
        raise click.UsageError("followers: exact couples every follower in one computation: it cannot run as agents")
    record_path = None if record_path is None else Path(record_path)
    result = run_agents(fleet_path, fleet, duration_s=duration, record_path=record_path, limits=limits,
                        realtime=realtime, say=lambda line: click.echo(line, err=True))
    try:
        if result.record_path is None or not result.record_path.exists():
            why = result.detail or ("stopped by the operator before the first tick" if result.exit_status == 130
                                    else "no recording")
            click.echo(f"error: {why}", err=True)
            sys.exit(result.exit_status or EXIT_ERROR)
        try:
            v = verdict(read_recording(result.record_path))
        except RecordingError as exc:  # stopped before a tick was recorded
            click.echo(f"error: {exc}", err=True)
            sys.exit(result.exit_status or EXIT_ERROR)
        reason = "operator: stopped" if result.exit_status == 130 else "duration"
        if as_json:
            out = v.to_dict() | {"agents": result.agent_status, "reason": reason,
                                 "record": str(record_path) if record_path else None}
            click.echo(json.dumps(out, indent=2, default=json_value))
        else:
            pace = "real time" if realtime else "lock-step"
            click.echo(format_verdict(fleet, v, f"{reason}; {len(result.agent_status)} agents, {pace}"))
            if record_path:
                click.echo(f"recorded to {record_path}")
    finally:
        cleanup()
    if result.exit_status:
        sys.exit(result.exit_status)
    sys.exit(EXIT_OK if v.ok else EXIT_CLAIM)
