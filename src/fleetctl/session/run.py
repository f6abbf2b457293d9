"""Open a fleet's adapters, run its loop, close everything: the scripting API.

    >>> from fleetctl.session import run
    >>> result = run("config/sim8.yaml", dry_run=True, duration_s=20, record=None)
    >>> result.verdict.ok, result.verdict.min_distance
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import structlog

from fleetctl.config import Adapter, Fleet, Limits, load_fleet_with_source
from fleetctl.control.analysis import Plan
from fleetctl.errors import FleetError
from fleetctl.operator import By, OperatorStop
from fleetctl.reasons import End, Ending, EventKind
from fleetctl.session.adapters import open_adapters
from fleetctl.clock import Clock, MonotonicClock, SimClock
from fleetctl.session.loop import ControlLoop, pacing_source
from fleetctl.session.preflight import check_limits, preflight
from fleetctl.records import Event, RunInfo
from fleetctl.sinks.base import Sink
from fleetctl.sinks.eventlog import EventLog
from fleetctl.sinks.verdict import Metrics, Verdict

log = structlog.get_logger(__name__)

#: GIL switch interval for a run on the wall clock, s (CPython's default is 0.005).
REALTIME_SWITCH_INTERVAL_S = 0.0005


class RunAborted(FleetError):
    """The run stopped before its first tick; ``ending`` says why."""

    def __init__(self, ending: Ending):
        self.ending = ending
        super().__init__(f"stopped before the first tick: {ending}")


@dataclass
class RunResult:
    """What a run leaves: why it stopped, its verdict, its plan and where it was recorded."""

    ending: Ending
    verdict: Verdict
    plan: Plan
    record_path: Path | None
    ticks: int


def with_limits(fleet: Fleet, v_max: float | None, w_max: float | None) -> Fleet:
    """The fleet with its default limits replaced (robots' own limits are cleared too)."""
    limits = Limits.model_validate({"l": fleet.limits.l, "v_max": v_max, "w_max": w_max})
    robots = [r.model_copy(update={"v_max": None, "w_max": None}) for r in fleet.robots]
    return fleet.model_copy(update={"limits": limits, "robots": robots})


@contextlib.contextmanager
def operator_stop(stop: Callable[[OperatorStop], None]):
    """SIGINT and SIGTERM become an operator stop, given to ``stop`` (a session's command
    port: the loop then stops every robot); a second signal does not skip the stops. Only in
    the main thread, where signals arrive."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    def handler(signum: int, _frame) -> None:
        stop(OperatorStop(By.SIGNAL, signal.Signals(signum).name))

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_fleet(
    fleet: Fleet,
    fleet_text: str = "",
    *,
    dry_run: bool = True,
    realtime: bool = False,
    duration_s: float | None = None,
    sinks: Sequence[Sink] = (),
    shared: dict | None = None,
    on_loop: Callable[[ControlLoop], None] | None = None,
    poses: Adapter | None = None,
    force: bool = False,
    handle_signals: bool = True,
    say: Callable[[str], None] = lambda _line: None,
) -> RunResult:
    """Run a validated fleet and return its verdict.

    A dry run uses the simulated adapters and, unless ``realtime``, a simulated clock that
    runs as fast as the machine allows; otherwise the fleet's adapters on the wall clock,
    after a preflight simulation from the measured poses (refused unless ``force``). A
    real-time dry run of robots without limits is refused too, unless ``force``.
    ``say`` receives the lines the operator reads while it starts (the preflight's verdict).
    """
    clock = _clock(dry_run, realtime)
    the_plan = fleet.plan()
    metrics = Metrics(bounds=the_plan.bounds)
    source, links, _, kinds = open_adapters(fleet, clock, dry_run, shared, poses)
    if fleet.pacing == "frames":
        pacing_source(source)  # refused before anything starts
    loop = _observed_loop(fleet, source, links, clock, [metrics, *sinks])
    info = RunInfo.of(fleet, fleet_text, kinds, dry_run, clock.now_ns(), realtime=not isinstance(clock, SimClock))
    duration = duration_s if duration_s is not None else fleet.duration_s
    running = False
    with operator_stop(loop.commands.stop) if handle_signals else contextlib.nullcontext():
        try:
            source.start()
            started = (clock.now_ns(), _frames(source))
            check = None
            if not dry_run and fleet.safety.preflight.enabled:
                check = _preflight(fleet, loop, duration, force, say)
            elif dry_run and realtime:
                check = _check_limits(fleet, force, say)
            _start_sinks(loop, info, check)
            if not loop.stop_requested:
                _connect(fleet, source, links, clock, started, dry_run, say)
            if on_loop:
                on_loop(loop)
            running = True
            ending = loop.run(duration)  # stops and closes every link, whatever happens
        finally:
            if not running:
                loop.stop_all(loop.stop_requested or Ending(End.ERROR, "aborted before the first tick"))
            source.close()
    if loop.ticks == 0:
        raise RunAborted(ending)
    record = next((s.path for s in sinks if s.path), None)
    return RunResult(ending, metrics.verdict(), the_plan, record, loop.ticks)


def _observed_loop(fleet: Fleet, source, links, clock: Clock, sinks: list[Sink]) -> ControlLoop:
    """The loop with its observers: events are logged at their own level (holds and stops as
    warnings) by EventLog, and telemetry publishes when the fleet asks for it."""
    loop = ControlLoop(fleet, source, links, clock, [*sinks, EventLog()], log_events=False)
    if fleet.telemetry.enabled:
        from fleetctl.sinks.telemetry import ZenohTelemetry

        loop.sinks.append(ZenohTelemetry(fleet.telemetry, fleet.name, loop.commands))
    return loop


def _connect(fleet: Fleet, source, links, clock: Clock, started, dry_run: bool, say) -> None:
    """Connect every link; in the lab, say what each device answered."""
    for link in links.values():
        link.connect()
    if not dry_run:
        for line in device_lines(fleet, source, links, clock, started):
            say(line)


def _clock(dry_run: bool, realtime: bool) -> Clock:
    """A simulated clock for a dry run, else the wall clock."""
    if dry_run and not realtime:
        return SimClock()
    # The recorder's writer and the adapters' threads share the GIL with the loop; a short
    # switch interval hands it back to a loop whose deadline has come within 0.5 ms instead
    # of the default 5 ms.
    sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
    return MonotonicClock()


def _preflight(fleet: Fleet, loop: ControlLoop, duration: float | None, force: bool,
               say: Callable[[str], None]):
    """The preflight from the poses measured now (cancelled by an operator stop), said."""
    say("preflight: simulating the fleet from the poses measured now (Ctrl-C: no robot moves)")
    check = preflight(fleet, loop.source, loop.clock, duration, force, lambda: loop.stop_requested is not None)
    if check is not None:
        say(str(check))
    return check


def _check_limits(fleet: Fleet, force: bool, say: Callable[[str], None]):
    """A real-time dry run's preflight (every robot has limits); said when forced."""
    check = check_limits(fleet, force)
    if check is not None:
        say(str(check))
    return check


def _start_sinks(loop: ControlLoop, info: RunInfo, check) -> None:
    """Every sink's start (a recorder that cannot open fails before a robot connects), then
    the preflight's verdict as the run's first event."""
    for sink in loop.sinks:
        sink.on_start(info)
    if check is not None:
        kind, level = (EventKind.PREFLIGHT, "info") if check.safe else (EventKind.PREFLIGHT_FORCED, "warning")
        loop.emit_event(Event(0.0, kind, str(check), level=level))


def _frames(source) -> int | None:
    status = source.status()
    return status.get("frames_received")


def device_lines(fleet: Fleet, source, links, clock: Clock, started: tuple[int, int | None]) -> list[str]:
    """One line per device as it answered at start: the mocap (application, version,
    transport, frame rate, bodies) and each robot's link (model, battery, command rate)."""
    st = dict(source.status())
    server = st.get("server") or {}
    head = f"mocap: {type(source).__name__}"
    if server:
        head = f"mocap: {server.get('app')} {server.get('app_version')}, NatNet {server.get('natnet_version')}"
    if st.get("transport"):
        head += f" over {st['transport']}"
    frames, (t0, f0) = st.get("frames_received"), started
    dt = (clock.now_ns() - t0) * 1e-9
    if frames is not None and f0 is not None and dt > 0.2:
        head += f", {(frames - f0) / dt:.0f} frames/s"
    wanted = st.get("bodies") or {}
    unresolved = st.get("unresolved_bodies") or []
    if wanted:
        head += ", bodies " + ", ".join(f"{b}={i}" for b, i in wanted.items())
    if unresolved:
        head += "; NOT streamed: " + ", ".join(map(str, unresolved))
    lines = [head]
    for rid, link in links.items():
        status = link.status()
        what = status.detail.split(";", 1)[0] if status.detail else type(link).__name__
        line = f"robot {rid}: {what}, {'connected' if status.connected else 'NOT connected'}"
        if status.battery_v is not None:
            line += f", battery {status.battery_v:.1f} V"
        line += ", motors on" if status.motors_enabled else ", motors off"
        said = link.describe()
        rate, capacity = said.command_rate_hz, said.capacity_hz
        if capacity is not None and rate is not None:
            line += f"; {rate:g} setpoints/s of the {capacity:.1f} its link carries"
            if rate > capacity:
                line += " (lower robot_link.settings.command_rate_hz)"
        lines.append(line)
    if fleet.pacing == "frames":
        lines.append(f"pacing: a tick as each frame arrives, at most {fleet.max_rate_hz:g} Hz, at least every "
                     f"{fleet.safety.pose_timeout_s:g} s (the preflight simulated frames at rate_hz = "
                     f"{fleet.rate_hz:g} Hz; set it to the mocap's rate)")
    rates = {link.describe().command_rate_hz for link in links.values()} - {None}
    if rates and fleet.rate_hz > max(rates):
        lines.append(f"note: the loop computes {fleet.rate_hz:g} commands/s and each link writes its newest at "
                     f"{max(rates):g}/s; a link_saturated warning says just that (nothing queues). If it says "
                     "requested_hz above the link's capacity_hz for command_rate_hz itself, lower "
                     "robot_link.settings.command_rate_hz")
    return lines


def run(
    path: str | Path,
    *,
    dry_run: bool = True,
    realtime: bool = False,
    duration_s: float | None = None,
    record: str | Path | None = None,
    limits: tuple[float, float] | None = None,
) -> RunResult:
    """Load a fleet file and run it (see :func:`run_fleet`); records to ``record`` if given."""
    from fleetctl.sinks.recorder import (
        Recorder,  # the recorder's dependencies load only when asked
    )

    fleet, text = load_fleet_with_source(path)
    if limits is not None:
        fleet = with_limits(fleet, *limits)
    sinks = [Recorder(record)] if record else []
    return run_fleet(fleet, text, dry_run=dry_run, realtime=realtime, duration_s=duration_s, sinks=sinks)
