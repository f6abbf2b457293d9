"""The audit of a recording: the same verdict as the run's, from the same
:class:`~fleetctl.sinks.verdict.Metrics` sink, and the figures ``fleetctl replay`` prints.
The recording itself is checked too (:mod:`~fleetctl.audit.jumps`): one that shows a robot
in two places adds a failed claim to the verdict, so a clean one replays to the run's own.

    report(read_recording(path))["verdict"]     # the figures of control-law.md §7
"""

from __future__ import annotations

import numpy as np

from fleetctl.audit.jumps import JumpCheck, Jumps
from fleetctl.sinks.reading import Recording
from fleetctl.audit.recording import Series, run_info, series
from fleetctl.control.geometry import pairwise_distances
from fleetctl.reasons import cause_of, event_kind
from fleetctl.records import Event, TickRecord
from fleetctl.sinks.verdict import Metrics, Verdict


def verdict(rec: Recording, s: Series | None = None) -> Verdict:
    """The run's verdict, computed by the same :class:`Metrics` sink as the run's; a
    recording with a robot in two places fails the claim of :mod:`~fleetctl.audit.jumps`."""
    return audit(rec, s)[0]


def audit(rec: Recording, s: Series | None = None) -> tuple[Verdict, Jumps]:
    """The verdict and the recording's pose jumps, in one pass over its ticks."""
    s = s or series(rec)
    bounds = rec.fleet.plan().bounds
    metrics, jumps = Metrics(bounds=bounds), JumpCheck(bounds)
    info = run_info(rec)
    metrics.on_start(info)
    jumps.on_start(info)
    for k in range(len(s.t)):
        tick = _tick_record(s, k)
        metrics.on_tick(tick)
        jumps.on_tick(tick)
    for e in rec.events:
        if e.get("data", {}).get("by") != "recorder":  # the run's sinks never saw the recorder's own
            metrics.on_event(_event(e))
    v, found = metrics.verdict(), jumps.result()
    if not found.ok:
        v.claims.append(found.claim())
    return v, found


def _tick_record(s: Series, k: int) -> TickRecord:
    """Tick ``k`` as the run's sinks saw it; a fresh pose's age is its frame's (the tick's)."""
    n = len(s.ids)
    return TickRecord(
        tick=int(s.tick[k]), t=float(s.t[k]), t_ns=int(s.t_ns[k]), ref_p=s.ref[k, :2], ref_v=s.ref[k, 2:],
        pose=s.pose[k], pose_valid=s.pose_valid[k], pose_age_s=np.full(n, s.frame_age_s[k]), front=s.front[k],
        distances=pairwise_distances(s.front[k]), target=s.target[k], nominal=s.nominal[k], repulsive=s.repulsive[k], u=s.u[k], v=s.v[k], w=s.w[k],
        saturated=s.saturated[k], stopped=s.stopped[k], lateness_s=float(s.lateness_s[k]),
        compute_s=float(s.compute_s[k]), now_ns=int(s.now_ns[k]),
    )


def _event(e: dict) -> Event:
    return Event(e["t"], event_kind(e["kind"]), e["reason"], tuple(e.get("robots", ())), e.get("level", "info"),
                 cause_of(e.get("cause")), e.get("data", {}))


# ------------------------------------------------------------------ the report


def report(rec: Recording, s: Series | None = None, v: Verdict | None = None, jumps: Jumps | None = None) -> dict:
    """What a lab audits, as plain data: the file, the session, timing, the verdict, pose
    jumps, events. ``v`` and ``jumps`` as :func:`audit` gives them (computed if not)."""
    s = s or series(rec)
    if v is None or jumps is None:
        judged, jumps = audit(rec, s)
        v = v or judged
    meta = rec.run_metadata
    first, last = int(s.tick[0]), int(s.tick[-1])
    missing = (last - first + 1) - len(s.tick)
    span_s = (int(s.now_ns[-1]) - int(s.now_ns[0])) * 1e-9
    late_ms, comp_ms = s.lateness_s * 1e3, s.compute_s * 1e3
    period_s = 1.0 / rec.fleet.rate_hz  # frame-paced: the frame period rate_hz expects
    paced = rec.fleet.pacing == "frames"
    return {
        "file": str(rec.path),
        "size_bytes": rec.size_bytes,
        "complete": rec.complete,
        "truncation": rec.truncation,
        "session": {
            "fleet": rec.fleet.name,
            "fleetctl_version": meta.get("version"),
            "host": meta.get("host"),
            "started_utc": meta.get("started_utc"),
            "command": meta.get("command"),
            "pose_source": meta.get("pose_source"),
            "robot_link": meta.get("robot_link"),
            "dry_run": meta.get("dry_run") == "true",
        },
        "robots": [{"id": i, "role": r} for i, r in zip(s.ids, s.roles)],
        "ticks": {"recorded": len(s.tick), "first": first, "last": last, "missing": missing,
                  "recorder_dropped": _recorder_dropped(rec)},
        "duration_s": float(s.t[-1] - s.t[0]),
        "pacing": rec.fleet.pacing,
        "rate_hz": {"nominal": rec.fleet.rate_hz, "achieved": (last - first) / span_s if span_s > 0 else None,
                    **({"max": rec.fleet.max_rate_hz} if paced else {})},
        "interval_ms": _percentiles(np.diff(s.t) * 1e3) if paced and len(s.t) > 1 else None,
        "overruns": int(np.sum(s.lateness_s > period_s)),
        "lateness_ms": _percentiles(late_ms),
        "compute_ms": _percentiles(comp_ms),
        "stop_reason": _stop_reason(rec),
        "verdict": v.to_dict(),
        "jumps": jumps.to_dict(),
        "events": [
            {k: e.get(k) for k in ("t", "tick", "kind", "level", "reason", "robots")} for e in rec.events
        ],
        "channels": {topic: {"schema": rec.channels.get(topic, ""), "messages": n} for topic, n in sorted(rec.counts.items())},
    }


def _percentiles(x: np.ndarray) -> dict[str, float]:
    return {"p50": float(np.percentile(x, 50)), "p90": float(np.percentile(x, 90)),
            "p99": float(np.percentile(x, 99)), "max": float(x.max())}


def _recorder_dropped(rec: Recording) -> int:
    """Records the recorder dropped: its closing count, else the last tick's running count."""
    closing = rec.metadata.get("recording", {}).get("dropped")
    if closing is not None:
        return int(closing)
    return int(rec.timing[rec.ticks[-1]]["dropped"])


def _stop_reason(rec: Recording) -> str | None:
    stops = [e["reason"] for e in rec.events if e["kind"] == "stop"]
    return stops[-1] if stops else rec.metadata.get("recording", {}).get("stop_reason")


# ------------------------------------------------------------------ recompute
