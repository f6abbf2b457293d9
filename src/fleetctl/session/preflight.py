"""Preflight: simulate the fleet from where the robots stand, and refuse what would break.

Like the Robotarium's simulator, a real run first simulates the same fleet and config
(same law, same safety gate) from the poses measured at start, and refuses to start if the
simulation predicts a collision (distance < d), a geofence exit or sustained saturation.
A real-time dry run rehearses the lab: its preflight checks only that every robot has
limits (:func:`check_limits`), since the run itself is the simulation.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import structlog

from fleetctl.config import Fleet
from fleetctl.errors import FleetError, PoseSourceError
from fleetctl.reasons import End, Ending
from fleetctl.interfaces import INITIAL_POSES_KEY, PoseSource
from fleetctl.session.adapters import describe_links, open_adapters
from fleetctl.session.modelled import modelled_links
from fleetctl.clock import Clock, SimClock
from fleetctl.session.loop import ControlLoop
from fleetctl.records import RunInfo, TickRecord
from fleetctl.sinks.base import Sink
from fleetctl.sinks.verdict import Metrics, Verdict

log = structlog.get_logger(__name__)


@dataclass
class PreflightVerdict:
    """``safe`` when no finding; ``findings`` says what the simulation predicts, one per line."""

    safe: bool
    findings: list[str]
    verdict: Verdict | None  # None: nothing was simulated (check_limits)
    duration_s: float
    start: str = "fleet file's sim.initial"
    notes: list[str] = field(default_factory=list)
    unlimited: list[str] = field(default_factory=list)  # robots without v_max or w_max

    def __str__(self) -> str:
        what = f"{self.duration_s:g} s simulated from the {self.start}" if self.verdict else self.start
        head = f"preflight ({what}): " + ("SAFE for the lab" if self.safe else "REFUSED")
        v = self.verdict
        if v is None:
            return "\n".join([head] + [f"  - {f}" for f in self.findings] + [f"  note: {n}" for n in self.notes])
        longest = max(v.saturated_longest_s.items(), key=lambda kv: kv[1], default=("—", 0.0))
        form = max(v.formation_max_after.values(), default=0.0)
        lines = [head, f"  closest approach {v.min_distance:.4f} m at t = {v.min_distance_t:.2f} s "
                       f"({v.min_distance_pair[0]}–{v.min_distance_pair[1]}); largest |v| {v.max_v:.2f} m/s,"
                       f" |w| {v.max_w:.2f} rad/s; longest saturation {longest[1]:.2f} s ({longest[0]})",
                 "  predicted errors after the transient: " + _predicted(v, form)]
        lines += [f"  - {f}" for f in self.findings] + [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def _predicted(v: Verdict, form: float) -> str:
    """The law's errors the verdict measured, those that apply to it (another law may have
    no main leader to track, no followers to contain)."""
    parts = [] if math.isnan(v.tracking_max_after) else [f"tracking {v.tracking_max_after * 1e3:.1f} mm"]
    parts += [f"formation {form * 1e3:.1f} mm"] if v.formation_max_after else []
    parts += [f"containment {v.containment_max_after * 1e3:.1f} mm"] if v.followers_inside_since else []
    return ", ".join(parts) or "none measured"


class PreflightRefused(FleetError):
    """The preflight simulation predicts an unsafe run; ``verdict`` says why."""

    def __init__(self, verdict: PreflightVerdict):
        self.verdict = verdict
        super().__init__(str(verdict))


class _Cancel(Sink):
    """Stops the simulation as soon as ``cancelled()`` says the operator asked."""

    def __init__(self, cancelled: Callable[[], bool]):
        self.cancelled = cancelled
        self.loop: ControlLoop | None = None

    def on_tick(self, record: TickRecord) -> None:
        if self.cancelled():
            self.loop.request_stop(Ending(End.OPERATOR, "preflight cancelled"))


def _simulated_verdict(fleet: Fleet, duration_s: float, shared: dict,
                       cancelled: Callable[[], bool]) -> Verdict | None:
    """Run ``fleet`` on the simulated adapters and a simulated clock; its verdict (None if
    cancelled). The loop logs nothing: these events are a prediction, not the run's."""
    clock = SimClock()
    metrics, cancel = Metrics(bounds=fleet.plan().bounds), _Cancel(cancelled)
    source, links, _, kinds = open_adapters(fleet, clock, dry_run=True, shared=shared)
    links = modelled_links(links, describe_links(fleet), clock)  # as the lab's links drive them
    loop = cancel.loop = ControlLoop(fleet, source, links, clock, [metrics, cancel], log_events=False)
    metrics.on_start(RunInfo.of(fleet, "", kinds, True, clock.now_ns(), realtime=False))
    with source:
        for link in links.values():
            link.connect()
        ending = loop.run(duration_s)
    if ending.end is End.OPERATOR:
        return None
    if ending.end is not End.DURATION:
        raise FleetError(f"preflight simulation ended early: {ending}")
    return metrics.verdict()


def simulate(fleet: Fleet, initial: dict[str, tuple[float, float, float]] | None = None,
             duration_s: float | None = None, for_lab: bool = False,
             cancelled: Callable[[], bool] = lambda: False) -> PreflightVerdict | None:
    """Simulate ``fleet`` (from ``initial`` poses if given) and judge it; ``for_lab`` also
    requires every robot to have speed and turn-rate limits (the robots have them anyway:
    a law that asks for more than they can do is simulated wrongly)."""
    cfg = fleet.safety.preflight
    duration = cfg.duration_s or duration_s or fleet.duration_s or 60.0
    shared = {INITIAL_POSES_KEY: initial} if initial else {}
    # The simulation is ideal (no mocap noise) so it judges the plan, not the noise model;
    # it publishes nothing and does not take the operator's signals.
    ideal = fleet.model_copy(update={
        "sim": fleet.sim.model_copy(update={"noise_m": 0, "noise_rad": 0, "loss": 0}),
        "telemetry": fleet.telemetry.model_copy(update={"enabled": False}),
    })
    v = _simulated_verdict(ideal, duration, shared, cancelled)
    if v is None:
        return None
    d = fleet.avoidance.d
    findings, unlimited = [], unlimited_robots(fleet) if for_lab else []
    if unlimited:
        findings.append(_no_limits(unlimited))
    if v.min_distance < d:
        findings.append(
            f"collision predicted: {v.min_distance_pair[0]}–{v.min_distance_pair[1]} at "
            f"{v.min_distance:.4f} m < d = {d:g} m (t = {v.min_distance_t:.2f} s)"
        )
    exits = [e for e in v.events if e["kind"] == "geofence"]
    for e in exits[:5]:
        findings.append(f"geofence exit predicted: {', '.join(e['robots'])} at t = {e['t']:.2f} s")
    for rid, longest in v.saturated_longest_s.items():
        if longest > cfg.max_saturation_s:
            findings.append(f"sustained saturation: {rid} saturated for {longest:.2f} s > {cfg.max_saturation_s:g} s")
    estops = [e for e in v.events if e["kind"] == "estop"]
    for e in estops[:5]:
        findings.append(f"distance e-stop predicted: {', '.join(e['robots'])} at t = {e['t']:.2f} s")
    start = "poses measured at start" if initial else "fleet file's sim.initial"
    notes = [f"ticks paced by the frames: simulated with the mocap at rate_hz = {fleet.rate_hz:g} frames/s "
             f"(at most max_rate_hz = {fleet.max_rate_hz:g} ticks/s)"] if fleet.pacing == "frames" else []
    return PreflightVerdict(not findings, findings, v, duration, start, notes=notes, unlimited=unlimited)


def unlimited_robots(fleet: Fleet) -> list[str]:
    """The robots without a speed or a turn-rate limit (their own or the fleet's)."""
    return [r.id for r in fleet.robots if fleet.limit(r, "v_max") is None or fleet.limit(r, "w_max") is None]


def _no_limits(robots: list[str]) -> str:
    return (f"no speed or turn-rate limit for {', '.join(robots)}: set limits.v_max and "
            "limits.w_max to what the robots can do (or --limits V W)")


def check_limits(fleet: Fleet, force: bool) -> PreflightVerdict | None:
    """The preflight of a real-time dry run: a robot without limits is driven on the wall
    clock at whatever the law asks, as no lab robot can be. Refused
    (:class:`PreflightRefused`) unless ``force``; None when every robot has limits."""
    unlimited = unlimited_robots(fleet)
    if not unlimited:
        return None
    verdict = PreflightVerdict(False, [_no_limits(unlimited)], None, 0.0, "real-time dry run: limits only",
                               unlimited=unlimited)
    log.info("preflight", safe=False, findings=verdict.findings)
    if not force:
        raise PreflightRefused(verdict)
    return verdict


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
    describe = getattr(source, "describe_failure", None)  # a pose source that can say what arrived
    detail = f" {describe()}" if callable(describe) else ""
    raise PoseSourceError(f"no tracked pose within {timeout_s:g} s for {', '.join(missing)}.{detail}")


def preflight(fleet: Fleet, source: PoseSource, clock: Clock, duration: float | None, force: bool,
              cancelled: Callable[[], bool] = lambda: False) -> PreflightVerdict | None:
    """Simulate the fleet from the poses ``source`` measures now; refuse an unsafe run
    (:class:`PreflightRefused`) unless ``force``. None: the operator cancelled it."""
    verdict = simulate(fleet, measured_poses(fleet, source, clock), duration, for_lab=True, cancelled=cancelled)
    if verdict is None:
        return None
    log.info("preflight", safe=verdict.safe, findings=verdict.findings)
    if not verdict.safe and not force:
        raise PreflightRefused(verdict)
    return verdict
