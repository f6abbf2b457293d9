"""Open a fleet's adapters, run its loop, close everything: the scripting API.

    >>> import fleetctl.runtime as rt
    >>> result = rt.run("config/sim8.yaml", dry_run=True, duration_s=20, record=None)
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

from fleetctl._adapters import (
    POSE_SOURCE_GROUP,
    ROBOT_LINK_GROUP,
    AdapterContext,
    PoseSource,
    RobotLink,
    load_adapter,
)
from fleetctl.analysis import Plan, plan
from fleetctl.clock import Clock, MonotonicClock, SimClock
from fleetctl.config import Adapter, Fleet, Limits, load_fleet_with_source, validate_settings
from fleetctl.loop import ControlLoop
from fleetctl.metrics import Metrics, Verdict
from fleetctl.errors import FleetError, PoseSourceError
from fleetctl.records import Event, RunInfo, Sink

log = structlog.get_logger(__name__)

#: GIL switch interval for a run on the wall clock, s (CPython's default is 0.005).
REALTIME_SWITCH_INTERVAL_S = 0.0005


class RunAborted(FleetError):
    """The run stopped before its first tick; ``reason`` says why."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(f"stopped before the first tick: {reason}")


@dataclass
class RunResult:
    """What a run leaves: why it stopped, its verdict, its plan and where it was recorded."""

    reason: str
    verdict: Verdict
    plan: Plan
    record_path: Path | None
    ticks: int


def with_limits(fleet: Fleet, v_max: float | None, w_max: float | None) -> Fleet:
    """The fleet with its default limits replaced (robots' own limits are cleared too)."""
    limits = Limits.model_validate({"l": fleet.limits.l, "v_max": v_max, "w_max": w_max})
    robots = [r.model_copy(update={"v_max": None, "w_max": None}) for r in fleet.robots]
    return fleet.model_copy(update={"limits": limits, "robots": robots})


def open_adapters(
    fleet: Fleet, clock: Clock, dry_run: bool, shared: dict | None = None, poses: Adapter | None = None
) -> tuple[PoseSource, dict[str, RobotLink], AdapterContext, tuple[str, str]]:
    """Construct the pose source and one link per robot (sim ones for a dry run).

    ``poses`` replaces the pose source (e.g. ``Adapter(kind="replay", settings={"path": ...})``).
    """
    context = AdapterContext(fleet=fleet, clock=clock, shared=shared or {})
    src_cfg = fleet.pose_source if not dry_run else fleet.pose_source.model_copy(update={"kind": "sim", "settings": {}})
    src_cfg = poses or src_cfg
    link_cfg = fleet.robot_link if not dry_run else fleet.robot_link.model_copy(update={"kind": "sim", "settings": {}})
    src_cls = load_adapter(POSE_SOURCE_GROUP, src_cfg.kind)
    link_cls = load_adapter(ROBOT_LINK_GROUP, link_cfg.kind)
    source = src_cls(validate_settings(src_cls, src_cfg.settings), context)
    link_settings = validate_settings(link_cls, link_cfg.settings)
    links = {r.id: link_cls(r, link_settings, context) for r in fleet.robots}
    return source, links, context, (src_cfg.kind, link_cfg.kind)


@contextlib.contextmanager
def _operator_stop(loop: ControlLoop):
    """SIGINT and SIGTERM ask the loop to stop (it then stops every robot); a second
    signal does not skip the stops. Only in the main thread, where signals arrive."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    handler = lambda signum, _frame: loop.request_stop(signal.Signals(signum).name)  # noqa: E731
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
) -> RunResult:
    """Run a validated fleet and return its verdict.

    A dry run uses the simulated adapters and, unless ``realtime``, a simulated clock that
    runs as fast as the machine allows; otherwise the fleet's adapters on the wall clock,
    after a preflight simulation from the measured poses (refused unless ``force``).
    """
    clock: Clock = SimClock() if dry_run and not realtime else MonotonicClock()
    if isinstance(clock, MonotonicClock):
        # The recorder's writer and the adapters' threads share the GIL with the loop; a short
        # switch interval hands it back to a loop whose deadline has come within 0.5 ms
        # instead of the default 5 ms.
        sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
    the_plan = plan(fleet)
    metrics = Metrics(bounds=the_plan.bounds)
    source, links, _, kinds = open_adapters(fleet, clock, dry_run, shared, poses)
    loop = ControlLoop(fleet, source, links, clock, [metrics, *sinks])
    if fleet.telemetry.enabled:
        from fleetctl.telemetry import Telemetry

        loop.sinks.append(Telemetry(fleet.telemetry, fleet.name, loop))
    info = RunInfo(
        fleet=fleet,
        fleet_text=fleet_text,
        ids=loop.ids,
        roles=tuple(r.value for r in loop.law.graph.roles),
        pose_source=kinds[0],
        robot_link=kinds[1],
        dry_run=dry_run,
        start_ns=clock.now_ns(),
        period_s=1.0 / fleet.rate_hz,
    )
    duration = duration_s if duration_s is not None else fleet.duration_s
    running = False
    with _operator_stop(loop) if handle_signals else contextlib.nullcontext():
        try:
            source.start()
            check = None
            if not dry_run and fleet.safety.preflight.enabled:
                check = _preflight(fleet, source, clock, duration, force)
            for sink in loop.sinks:  # a recorder that cannot open fails before a robot connects
                getattr(sink, "on_start", lambda _i: None)(info)
            if check is not None:
                kind, level = ("preflight", "info") if check.safe else ("preflight_forced", "warning")
                loop.emit_event(Event(0.0, kind, str(check), level=level))
            if not loop.stop_requested:
                for link in links.values():
                    link.connect()
            if on_loop:
                on_loop(loop)
            running = True
            reason = loop.run(duration)  # stops and closes every link, whatever happens
        finally:
            if not running:
                loop.stop_all("aborted before the first tick")
            source.close()
    if loop.ticks == 0:
        raise RunAborted(reason)
    record = next((getattr(s, "path", None) for s in sinks if getattr(s, "path", None)), None)
    return RunResult(reason, metrics.verdict(), the_plan, record, loop.ticks)


def measured_poses(fleet: Fleet, source: PoseSource, clock: Clock, timeout_s: float = 5.0) -> dict:
    """{robot id: (x, y, theta)} from the first frame in which every robot is tracked."""
    deadline = clock.now_ns() + int(timeout_s * 1e9)
    missing = [r.id for r in fleet.robots]
    while clock.now_ns() < deadline:
        frame = source.latest()
        poses = {r.id: frame.bodies.get(r.body_key) for r in fleet.robots}
        missing = [rid for rid, p in poses.items() if p is None or not p.valid]
        if not missing:
            return {rid: (p.x, p.y, p.theta) for rid, p in poses.items()}
        clock.sleep_until(clock.now_ns() + 10_000_000)
    raise PoseSourceError(f"no tracked pose within {timeout_s:g} s for {', '.join(missing)}")


def _preflight(fleet: Fleet, source: PoseSource, clock: Clock, duration: float | None, force: bool):
    from fleetctl.preflight import PreflightRefused, simulate

    verdict = simulate(fleet, measured_poses(fleet, source, clock), duration, for_lab=True)
    log.info("preflight", safe=verdict.safe, findings=verdict.findings)
    if not verdict.safe and not force:
        raise PreflightRefused(verdict)
    return verdict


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
    from fleetctl.recording import Recorder

    fleet, text = load_fleet_with_source(path)
    if limits is not None:
        fleet = with_limits(fleet, *limits)
    sinks = [Recorder(record)] if record else []
    return run_fleet(fleet, text, dry_run=dry_run, realtime=realtime, duration_s=duration_s, sinks=sinks)
