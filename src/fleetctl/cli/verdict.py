"""A verdict as the operator reads it (``run``, ``replay`` and a distributed run print it)."""

from __future__ import annotations

from fleetctl.config import Fleet
from fleetctl.sinks.verdict import Verdict


def format_verdict(fleet: Fleet, v: Verdict, reason: str, partial: bool = False) -> str:
    """The verdict as the operator reads it; ``partial``: the run ended before its
    duration, so its figures are those of the part that ran."""
    lines = [
        f"{fleet.name}: {v.duration_s:.2f} s, {v.ticks} ticks ({reason})"
        + ("; PARTIAL run: the figures below cover only what ran" if partial else ""),
    ]
    if any(r.role.value == "main_leader" for r in fleet.robots):  # a law without leaders tracks nothing
        lines.append(f"  tracking error (main leader)   final {v.tracking_final:.2e} m, max after transient {v.tracking_max_after:.2e} m")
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
