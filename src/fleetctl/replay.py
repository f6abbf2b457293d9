"""Audit a recording: read it (up to a break, if the run was killed), rebuild the verdict
with :class:`fleetctl.metrics.Metrics`, and re-run the control law on its pose frames.

    rec = read_recording("logs/2026-12-12T10-31-02.mcap")
    rec.complete, rec.truncation        # summary present? why reading stopped
    report(rec)["verdict"]              # the figures of control-law.md §7
    recompute(rec).identical            # the law gives the recorded commands, bit for bit
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Attachment, Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from fleetctl._adapters import PoseSourceBase, RobotLinkBase
from fleetctl._types import EMPTY_FRAME, BodyPose, PoseFrame, RobotStatus
from fleetctl.clock import SimClock
from fleetctl.config import Fleet, parse_fleet
from fleetctl.errors import FleetError, LinkError
from fleetctl.law import pairwise_distances
from fleetctl.metrics import Metrics, Verdict
from fleetctl.records import Event, RunInfo, TickRecord
from fleetctl.recording import (
    EVENTS_TOPIC,
    FLEET_RESOLVED,
    FLEET_YAML,
    POSES_TOPIC,
    STATE_TOPIC,
    STATUS_TOPIC,
    TIMING_TOPIC,
)

#: What a torn tail can raise while it is parsed (lz4 raises RuntimeError).
_TORN = (McapError, struct.error, ValueError, EOFError, RuntimeError)
try:
    import zstandard

    _TORN += (zstandard.ZstdError,)
except ImportError:  # pragma: no cover - mcap installs it
    pass

#: The channels read and decoded; the Foxglove ones are only counted.
_DECODED = (STATE_TOPIC, POSES_TOPIC, TIMING_TOPIC, STATUS_TOPIC, EVENTS_TOPIC)


class RecordingError(FleetError):
    """A file that is not a readable fleetctl recording."""


# ------------------------------------------------------------------ reading


@dataclass
class Recording:
    """What a recording holds, decoded. Per-tick channels are keyed by tick.

    complete: the file ends with its summary and footer (closed by the recorder).
    truncation: why reading stopped before the end (None for a complete file).
    """

    path: Path
    size_bytes: int
    complete: bool = False
    truncation: str | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    channels: dict[str, str] = field(default_factory=dict)  # topic → schema name
    counts: dict[str, int] = field(default_factory=dict)  # topic → messages read
    states: dict[int, dict] = field(default_factory=dict)
    frames: dict[int, dict] = field(default_factory=dict)
    timing: dict[int, dict] = field(default_factory=dict)
    status: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)

    @cached_property
    def ticks(self) -> list[int]:
        """Ticks whose state and timing were both read (a torn tail may hold half a tick)."""
        return sorted(set(self.states) & set(self.timing))

    @cached_property
    def fleet(self) -> Fleet:
        """The fleet as run: the resolved config if recorded, else the fleet file."""
        for name in (FLEET_RESOLVED, FLEET_YAML):
            if name in self.attachments:
                return parse_fleet(self.attachments[name].decode(), f"{self.path}:{name}")[0]
        raise RecordingError(f"{self.path}: no fleet config attached (the file is torn before its config)")

    @property
    def ids(self) -> tuple[str, ...]:
        first = self.states[self.ticks[0]]
        return tuple(r["id"] for r in first["robots"])

    @property
    def roles(self) -> tuple[str, ...]:
        first = self.states[self.ticks[0]]
        return tuple(r["role"] for r in first["robots"])

    @property
    def run_metadata(self) -> dict[str, str]:
        return self.metadata.get("fleetctl", {})


def read_recording(path: str | Path) -> Recording:
    """Read a recording record by record; a torn tail ends the reading and is reported.

    :raises RecordingError: not an MCAP file, or no tick could be read.
    """
    path = Path(path)
    rec = Recording(path=path, size_bytes=path.stat().st_size)
    with path.open("rb") as f:
        try:
            _read_records(StreamReader(f, validate_crcs=True).records, rec)
        except InvalidMagic as exc:
            raise RecordingError(f"{path}: not an MCAP file ({exc})") from None
        except _TORN as exc:
            rec.truncation = _torn(f.tell(), rec.size_bytes, exc)
    rec.events.sort(key=lambda e: (e["t"], e.get("tick", 0)))  # an overflowed event may be written late
    if not rec.ticks:
        raise RecordingError(f"{path}: no complete tick recorded" + (f" ({rec.truncation})" if rec.truncation else ""))
    return rec


def _torn(at: int, size: int, exc: Exception) -> str:
    if at >= size:  # the reader ran out of bytes: cut at a record boundary, or inside the last record
        cut = "" if isinstance(exc, EndOfFile) else "; its last record is cut short"
        return f"the file stops at byte {size} with no summary or footer (the recorder did not close it){cut}"
    return f"a torn record ends the file (byte {at} of {size}: {type(exc).__name__} {exc})".replace(" )", ")")


def _read_records(records, rec: Recording) -> None:
    schemas: dict[int, str] = {}
    topics: dict[int, str] = {}
    data_end = False
    for record in records:
        if isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel):
            topics[record.id] = record.topic
            rec.channels[record.topic] = schemas.get(record.schema_id, "")
        elif isinstance(record, Message):
            _take(rec, topics.get(record.channel_id, ""), record.data)
        elif isinstance(record, Attachment):
            rec.attachments[record.name] = record.data
        elif isinstance(record, Metadata):
            rec.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, DataEnd):
            data_end = True
        elif isinstance(record, Footer):
            rec.complete = data_end
    if not rec.complete:
        rec.truncation = "the file ends before its summary and footer (the recorder did not close it)"


def _take(rec: Recording, topic: str, data: bytes) -> None:
    rec.counts[topic] = rec.counts.get(topic, 0) + 1
    if topic not in _DECODED:
        return
    msg = json.loads(data)
    if topic == STATE_TOPIC:
        rec.states[msg["tick"]] = msg
    elif topic == POSES_TOPIC:
        rec.frames[msg["tick"]] = msg
    elif topic == TIMING_TOPIC:
        rec.timing[msg["tick"]] = msg
    elif topic == STATUS_TOPIC:
        rec.status.append(msg)
    else:
        rec.events.append(msg)


# ------------------------------------------------------------------ series and verdict


@dataclass
class Series:
    """Per-tick arrays of a recording (T ticks, N robots; m, m/s, rad/s, s)."""

    ids: tuple[str, ...]
    roles: tuple[str, ...]
    tick: np.ndarray  # T
    t: np.ndarray  # T, s since start
    pose: np.ndarray  # T×N×3
    front: np.ndarray  # T×N×2
    target: np.ndarray
    nominal: np.ndarray
    repulsive: np.ndarray
    u: np.ndarray
    v: np.ndarray  # T×N
    w: np.ndarray
    saturated: np.ndarray
    stopped: np.ndarray
    pose_valid: np.ndarray
    ref: np.ndarray  # T×4: m (x, y), ṁ (x, y)
    t_ns: np.ndarray  # T, deadlines
    now_ns: np.ndarray  # T, tick starts
    lateness_s: np.ndarray
    compute_s: np.ndarray


def series(rec: Recording) -> Series:
    """The recording's ticks as arrays (ticks in order; missing ones are absent)."""
    states = [rec.states[k] for k in rec.ticks]
    timing = [rec.timing[k] for k in rec.ticks]

    def xy(key: str) -> np.ndarray:
        return np.array([[(r[key]["x"], r[key]["y"]) for r in s["robots"]] for s in states], dtype=float)

    def per(key: str, dtype=float) -> np.ndarray:
        return np.array([[r[key] for r in s["robots"]] for s in states], dtype=dtype)

    pose = np.array([[(r["pose"]["x"], r["pose"]["y"], r["pose"]["theta"]) for r in s["robots"]] for s in states])
    ref = np.array([[s["reference"][k] for k in ("x", "y", "vx", "vy")] for s in states], dtype=float)
    return Series(
        ids=rec.ids, roles=rec.roles,
        tick=np.array(rec.ticks), t=np.array([s["t"] for s in states], dtype=float),
        pose=pose, front=xy("front"), target=xy("target"), nominal=xy("nominal"), repulsive=xy("repulsive"),
        u=xy("u"), v=per("v"), w=per("w"), saturated=per("saturated", bool), stopped=per("stopped", bool),
        pose_valid=per("pose_valid", bool), ref=ref,
        t_ns=np.array([m["t_ns"] for m in timing], dtype=np.int64),
        now_ns=np.array([m["now_ns"] for m in timing], dtype=np.int64),
        lateness_s=np.array([m["lateness_s"] for m in timing], dtype=float),
        compute_s=np.array([m["compute_s"] for m in timing], dtype=float),
    )


def run_info(rec: Recording) -> RunInfo:
    """The RunInfo of the recorded run, rebuilt from its metadata and config."""
    meta, fleet = rec.run_metadata, rec.fleet
    return RunInfo(
        fleet=fleet,
        fleet_text=rec.attachments.get(FLEET_YAML, b"").decode(),
        ids=rec.ids,
        roles=rec.roles,
        pose_source=meta.get("pose_source", "?"),
        robot_link=meta.get("robot_link", "?"),
        dry_run=meta.get("dry_run") == "true",
        start_ns=int(meta.get("start_ns", rec.timing[rec.ticks[0]]["t_ns"])),
        period_s=1.0 / fleet.rate_hz,
    )


def verdict(rec: Recording, s: Series | None = None) -> Verdict:
    """The run's verdict, computed by the same :class:`Metrics` sink as the run's."""
    from fleetctl.analysis import plan

    s = s or series(rec)
    metrics = Metrics(bounds=plan(rec.fleet).bounds)
    metrics.on_start(run_info(rec))
    for k in range(len(s.t)):
        metrics.on_tick(_tick_record(s, k))
    for e in rec.events:
        if e.get("data", {}).get("by") != "recorder":  # the run's sinks never saw the recorder's own
            metrics.on_event(_event(e))
    return metrics.verdict()


def _tick_record(s: Series, k: int) -> TickRecord:
    n = len(s.ids)
    return TickRecord(
        tick=int(s.tick[k]), t=float(s.t[k]), t_ns=int(s.t_ns[k]), ref_p=s.ref[k, :2], ref_v=s.ref[k, 2:],
        pose=s.pose[k], pose_valid=s.pose_valid[k], pose_age_s=np.full(n, math.nan), front=s.front[k],
        distances=pairwise_distances(s.front[k]), target=s.target[k], nominal=s.nominal[k], repulsive=s.repulsive[k], u=s.u[k], v=s.v[k], w=s.w[k],
        saturated=s.saturated[k], stopped=s.stopped[k], lateness_s=float(s.lateness_s[k]),
        compute_s=float(s.compute_s[k]), now_ns=int(s.now_ns[k]),
    )


def _event(e: dict) -> Event:
    return Event(e["t"], e["kind"], e["reason"], tuple(e.get("robots", ())), e.get("level", "info"), e.get("data", {}))


# ------------------------------------------------------------------ the report


def report(rec: Recording, s: Series | None = None, v: Verdict | None = None) -> dict:
    """What a lab audits, as plain data: the file, the session, timing, the verdict, events."""
    s = s or series(rec)
    v = v or verdict(rec, s)
    meta = rec.run_metadata
    first, last = int(s.tick[0]), int(s.tick[-1])
    missing = (last - first + 1) - len(s.tick)
    span_s = (int(s.now_ns[-1]) - int(s.now_ns[0])) * 1e-9
    late_ms, comp_ms = s.lateness_s * 1e3, s.compute_s * 1e3
    period_s = 1.0 / rec.fleet.rate_hz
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
        "rate_hz": {"nominal": rec.fleet.rate_hz, "achieved": (last - first) / span_s if span_s > 0 else None},
        "overruns": int(np.sum(s.lateness_s > period_s)),
        "lateness_ms": _percentiles(late_ms),
        "compute_ms": _percentiles(comp_ms),
        "stop_reason": _stop_reason(rec),
        "verdict": v.to_dict(),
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


@dataclass
class Difference:
    """A command that the law does not reproduce: recorded vs recomputed (m/s, rad/s)."""

    tick: int
    t: float
    robot: str
    recorded: tuple[float, float]
    recomputed: tuple[float, float]


@dataclass
class Recompute:
    """The recorded pose frames fed through the control law again, compared with the
    recorded commands bit for bit. ``incomplete`` says why fewer ticks were compared."""

    ticks: int
    commands: int
    differing: int
    per_robot: dict[str, dict[str, Any]]
    first: list[Difference]
    event_differences: list[str]
    incomplete: str | None = None

    @property
    def identical(self) -> bool:
        return self.differing == 0 and not self.event_differences

    def to_dict(self) -> dict:
        out = asdict(self)
        out["identical"] = self.identical
        return out


class _StepClock(SimClock):
    """A simulated clock the replay sets to each recorded tick's start."""

    def set_ns(self, t_ns: int) -> None:
        self.advance(t_ns - self.now_ns())


class _RecordedSource(PoseSourceBase):
    """Hands the loop the frame recorded for the tick being replayed."""

    def __init__(self) -> None:
        super().__init__()
        self.frame: PoseFrame = EMPTY_FRAME

    def _latest(self) -> PoseFrame:
        return self.frame


class _RecordedLink(RobotLinkBase):
    """A robot link that reports the recorded status, fails where the recorded run's send
    failed, and keeps what the loop sent (v m/s, w rad/s)."""

    def __init__(self, robot_id: str, fail_ticks: set[int]) -> None:
        super().__init__(robot_id)
        self.state = RobotStatus(connected=True)
        self.tick = 0
        self.fail_ticks = fail_ticks
        self.sent: dict[int, tuple[float, float]] = {}
        self.estops: list[int] = []

    def _send(self, v: float, w: float) -> None:
        if self.tick in self.fail_ticks:
            raise LinkError("send failed in the recorded run", self.robot_id)
        self.sent[self.tick] = (v, w)

    def _stop(self) -> None:
        pass

    def estop(self) -> None:
        self.estops.append(self.tick)

    def _status(self) -> RobotStatus:
        return self.state


class _Capture:
    """Sink keeping the recomputed commands and the events of each tick."""

    def __init__(self) -> None:
        self.records: dict[int, TickRecord] = {}
        self.events: list[tuple[int, str, tuple[str, ...]]] = []
        self.tick = 0

    def on_tick(self, record: TickRecord) -> None:
        self.records[record.tick] = record
        self.tick = record.tick + 1

    def on_event(self, event: Event) -> None:
        self.events.append((self.tick, event.kind, tuple(event.robots)))


def recompute(rec: Recording, listed: int = 20) -> Recompute:
    """Feed the recorded frames, clock times and link statuses through a fresh
    :class:`~fleetctl.loop.ControlLoop` with the recorded config, from tick 0, and compare
    its commands (and the safety gate's events) with the recorded ones, exact float
    equality. ``listed``: differences kept in full. Failed sends come from ``/fleet/timing``
    and the operator's confirmations from their ``operator_resume`` events."""
    from fleetctl.loop import ControlLoop

    fleet, ids = rec.fleet, rec.ids
    ticks, incomplete = _replayable_ticks(rec)
    source, clock, capture = _RecordedSource(), _StepClock(), _Capture()
    fails = _failed_sends(rec, ids)
    links = {rid: _RecordedLink(rid, fails.get(rid, set())) for rid in ids}
    loop = ControlLoop(fleet, source, links, clock, [capture])
    if tuple(loop.ids) != ids:
        raise RecordingError(f"the recorded config orders robots {loop.ids}, the recording {ids}")
    statuses = _status_by_tick(rec, ids)
    confirmed = _operator_resumes(rec)
    loop.t0_ns = rec.timing[ticks[0]]["t_ns"] if ticks else 0
    try:
        for k in ticks:
            timing = rec.timing[k]
            source.frame = _frame(rec.frames[k])
            for rid, link in links.items():
                link.tick, link.state = k, statuses(k, rid)
            for rid in confirmed.get(k, ()):
                loop.safety.confirm_resume(rid)
            clock.set_ns(timing["now_ns"])
            loop.step(timing["t_ns"])
    finally:
        for link in links.values():
            link.close()
    return _compare(rec, ticks, capture, listed, incomplete)


def _replayable_ticks(rec: Recording) -> tuple[list[int], str | None]:
    """Ticks 0, 1, … as long as state, timing and frame are all recorded (the law keeps
    state between ticks, so a gap ends the comparison)."""
    out: list[int] = []
    for k in rec.ticks:
        if k != len(out) or k not in rec.frames:
            why = "no pose frame" if k == len(out) else "missing (dropped by the recorder)"
            return out, f"stopped at tick {len(out)}: {why}; later ticks cannot be recomputed"
        out.append(k)
    return out, None


def _status_by_tick(rec: Recording, ids: tuple[str, ...]):
    """A function (tick, robot) → the RobotStatus the recorded run read at that tick: the
    newest status message at or before it (the recorder writes one whenever a field the
    safety gate reads changes)."""
    msgs = sorted(rec.status, key=lambda m: m["tick"])
    at = np.array([m["tick"] for m in msgs])
    parsed = [{s["id"]: _robot_status(s) for s in m["links"]} for m in msgs]
    default = RobotStatus(connected=True)

    def lookup(tick: int, rid: str) -> RobotStatus:
        i = int(np.searchsorted(at, tick, side="right")) - 1
        return parsed[i].get(rid, default) if i >= 0 else default

    return lookup


def _robot_status(s: dict) -> RobotStatus:
    odo, wheels = s.get("odometry"), s.get("wheel_velocities")
    return RobotStatus(
        connected=s["connected"],
        lost=s["lost"],
        link_age_s=math.inf if s["link_age_s"] is None else s["link_age_s"],
        odometry=None if odo is None else (odo["x"], odo["y"], odo["theta"]),
        wheel_velocities=None if wheels is None else (wheels["left"], wheels["right"]),
        battery_v=s["battery_v"],
        stalled=s["stalled"],
        motors_enabled=s["motors_enabled"],
        detail=s["detail"],
    )


def _failed_sends(rec: Recording, ids: tuple[str, ...]) -> dict[str, set[int]]:
    """Ticks whose send failed, per robot, as ``/fleet/timing`` recorded them."""
    out: dict[str, set[int]] = {}
    for k, timing in rec.timing.items():
        for rid in timing.get("send_failed", ()):
            out.setdefault(rid, set()).add(k)
    return out


def _operator_resumes(rec: Recording) -> dict[int, list[str]]:
    """tick → robots the operator confirmed before it: the gate records each confirmation
    as an ``operator_resume`` event at the first tick after it arrived."""
    out: dict[int, list[str]] = {}
    for e in rec.events:
        if e["kind"] == "operator_resume":
            out.setdefault(e["tick"], []).extend(e.get("robots", ()))
    return out


def _frame(msg: dict) -> PoseFrame:
    def num(x):
        return math.nan if x is None else x

    bodies = {b["name"]: BodyPose(num(b["x"]), num(b["y"]), num(b["theta"]), b["valid"]) for b in msg["bodies"]}
    return PoseFrame(bodies, msg["capture_ns"], msg["receive_ns"], msg["frame_number"], dict(msg["latency"]))


_LOOP_EVENTS_EXCLUDED = {"start", "stop", "preflight", "preflight_forced"}  # raised outside a tick


def _compare(rec: Recording, ticks: list[int], capture: _Capture, listed: int, incomplete: str | None) -> Recompute:
    ids = rec.ids
    per_robot = {rid: {"differing_ticks": 0, "first_tick": None, "max_abs_dv": 0.0, "max_abs_dw": 0.0} for rid in ids}
    first: list[Difference] = []
    differing = 0
    for k in ticks:
        state, again = rec.states[k], capture.records[k]
        for i, (rid, r) in enumerate(zip(ids, state["robots"])):
            rv, rw, cv, cw = r["v"], r["w"], float(again.v[i]), float(again.w[i])
            if rv == cv and rw == cw:
                continue
            differing += 1
            stats = per_robot[rid]
            stats["differing_ticks"] += 1
            stats["first_tick"] = k if stats["first_tick"] is None else stats["first_tick"]
            stats["max_abs_dv"] = max(stats["max_abs_dv"], abs(cv - rv))
            stats["max_abs_dw"] = max(stats["max_abs_dw"], abs(cw - rw))
            if len(first) < listed:
                first.append(Difference(k, state["t"], rid, (rv, rw), (cv, cw)))
    last = ticks[-1] if ticks else -1
    recorded = sorted(
        (e["tick"], e["kind"], tuple(e.get("robots", ())))
        for e in rec.events
        if e["kind"] not in _LOOP_EVENTS_EXCLUDED and e.get("tick", -1) <= last
    )
    again = sorted(capture.events)
    event_diffs = [f"recorded only: tick {t} {k} {list(r)}" for t, k, r in sorted(set(recorded) - set(again))]
    event_diffs += [f"recomputed only: tick {t} {k} {list(r)}" for t, k, r in sorted(set(again) - set(recorded))]
    return Recompute(len(ticks), len(ticks) * len(ids), differing, per_robot, first, event_diffs, incomplete)
