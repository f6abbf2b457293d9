"""Preflight: simulate the fleet from where the robots stand, and refuse what would break.

Like the Robotarium's simulator, a real run first simulates the same fleet and config
(same law, same safety gate) from the poses measured at start, and refuses to start if the
simulation predicts a collision (distance < d), a geofence exit or sustained saturation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from fleetctl._adapters import INITIAL_POSES_KEY
from fleetctl.config import Fleet
from fleetctl.errors import FleetError
from fleetctl.metrics import Verdict


@dataclass
class PreflightVerdict:
    """``safe`` when no finding; ``findings`` says what the simulation predicts, one per line."""

    safe: bool
    findings: list[str]
    verdict: Verdict
    duration_s: float
    start: str = "fleet file's sim.initial"
    notes: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        head = (
            f"preflight ({self.duration_s:g} s simulated from the {self.start}): "
            + ("SAFE for the lab" if self.safe else "REFUSED")
        )
        v = self.verdict
        lines = [head, f"  closest approach {v.min_distance:.4f} m at t = {v.min_distance_t:.2f} s "
                       f"({v.min_distance_pair[0]}–{v.min_distance_pair[1]})"]
        lines += [f"  - {f}" for f in self.findings] + [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


class PreflightRefused(FleetError):
    """The preflight simulation predicts an unsafe run; ``verdict`` says why."""

    def __init__(self, verdict: PreflightVerdict):
        self.verdict = verdict
        super().__init__(str(verdict))


def simulate(fleet: Fleet, initial: dict[str, tuple[float, float, float]] | None = None,
             duration_s: float | None = None, for_lab: bool = False) -> PreflightVerdict:
    """Simulate ``fleet`` (from ``initial`` poses if given) and judge it; ``for_lab`` also
    requires every robot to have speed and turn-rate limits (the robots have them anyway:
    a law that asks for more than they can do is simulated wrongly)."""
    from fleetctl.runtime import run_fleet

    cfg = fleet.safety.preflight
    duration = cfg.duration_s or duration_s or fleet.duration_s or 60.0
    shared = {INITIAL_POSES_KEY: initial} if initial else {}
    # The simulation is ideal (no mocap noise) so it judges the plan, not the noise model;
    # it publishes nothing and does not take the operator's signals.
    ideal = fleet.model_copy(update={
        "sim": fleet.sim.model_copy(update={"noise_m": 0, "noise_rad": 0, "loss": 0}),
        "telemetry": fleet.telemetry.model_copy(update={"enabled": False}),
    })
    result = run_fleet(ideal, dry_run=True, duration_s=duration, shared=shared, handle_signals=False)
    if result.reason != "duration":
        raise FleetError(f"preflight simulation ended early: {result.reason}")
    v = result.verdict
    d = fleet.avoidance.d
    findings = []
    if for_lab:
        unlimited = [r.id for r in fleet.robots if fleet.limit(r, "v_max") is None or fleet.limit(r, "w_max") is None]
        if unlimited:
            findings.append(f"no speed or turn-rate limit for {', '.join(unlimited)}: set limits.v_max and "
                            "limits.w_max to what the robots can do (or --limits V W)")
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
    return PreflightVerdict(not findings, findings, v, duration, start)
