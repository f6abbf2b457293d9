"""MCAP recording of a run: what a lab needs to audit, view and re-run a session.

Channels (JSON messages, ``jsonschema`` schemas; log time = the tick's clock time, ns):

=========================  ==========================  =============================================
topic                      schema                      rate
=========================  ==========================  =============================================
``/fleet/state``           ``fleetctl.FleetState``     every tick (the recording contract)
``/fleet/poses``           ``fleetctl.PoseFrame``      every tick: the frame the tick used, as the
                                                       pose source delivered it
``/fleet/timing``          ``fleetctl.LoopTiming``     every tick: deadline, start, lateness, compute
``/fleet/status``          ``fleetctl.Status``         ``status_hz`` (10 Hz), and at once when a field
                                                       the safety gate reads changes: every link's
                                                       RobotStatus, the pose source's counters
``/fleet/events``          ``fleetctl.Event``          every safety and lifecycle event
``/fleet/log``             ``foxglove.Log``            the same events, for Foxglove's Log panel
``/fleet/tf``              ``foxglove.FrameTransforms``  ``visual_hz`` (20 Hz): world → each robot
``/fleet/scene``           ``foxglove.SceneUpdate``    ``visual_hz``: leaders' hull, targets, m(t)
``/fleet/scene/robots``    ``foxglove.SceneUpdate``    1 Hz and when a robot stops or resumes: the
                                                       robots, drawn in their own (moving) frames
``/fleet/scene/reference`` ``foxglove.SceneUpdate``    1 Hz: the planned reference trajectory
``/fleet/front_points``    ``foxglove.PosesInFrame``   ``visual_hz``: every robot's front point
=========================  ==========================  =============================================

Attachments: ``fleet.yaml`` (the file as loaded) and ``fleet.resolved.json`` (the
validated config, limits overrides applied). Metadata ``fleetctl`` (version, host,
adapters, rates) at the start and ``recording`` (written, dropped, stop reason) at the end.

Off the hot path: the loop only puts the tick's record on a bounded queue; a writer
thread serialises and writes. A full queue drops the record and counts it (the count is
in every ``/fleet/timing`` message, a ``foxglove.Log`` warning and the closing metadata),
so a real-time loop never blocks; events are never dropped. A loop on a simulated clock
running ahead of the wall clock waits instead (``when_full``). Crash survival: the writer closes its chunk and flushes the file every
``flush_s`` (0.25 s) of wall time, so a SIGKILL loses at most that and what is queued;
every complete chunk stays readable (``fleetctl replay`` reads up to the break).
"""

from __future__ import annotations

import json
import math
import os
import platform
import queue
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import structlog
from mcap.writer import CompressionType, Writer

from fleetctl import __version__
from fleetctl.sinks import foxglove
from fleetctl.reasons import Ending, EventKind
from fleetctl.sinks.base import Event, RunInfo, Sink, TickRecord
from fleetctl.sinks.state import FLEET_STATE_SCHEMA, fleet_state, json_value
from fleetctl.control.reference import trajectory_point

log = structlog.get_logger(__name__)

STATE_TOPIC = "/fleet/state"
POSES_TOPIC = "/fleet/poses"
TIMING_TOPIC = "/fleet/timing"
STATUS_TOPIC = "/fleet/status"
EVENTS_TOPIC = "/fleet/events"
LOG_TOPIC = "/fleet/log"
TF_TOPIC = "/fleet/tf"
SCENE_TOPIC = "/fleet/scene"
ROBOTS_TOPIC = "/fleet/scene/robots"
REFERENCE_TOPIC = "/fleet/scene/reference"
FRONT_TOPIC = "/fleet/front_points"

FLEET_YAML = "fleet.yaml"
FLEET_RESOLVED = "fleet.resolved.json"

_NUM, _INT, _STR, _BOOL = {"type": "number"}, {"type": "integer"}, {"type": "string"}, {"type": "boolean"}
_NUM_OR_NULL = {"type": ["number", "null"]}

EVENT_SCHEMA = {
    "title": "fleetctl.Event",
    "type": "object",
    "required": ["t", "tick", "kind", "reason", "robots", "level"],
    "properties": {
        "t": {"type": "number", "description": "s since the run's first tick"},
        "tick": {"type": "integer", "description": "the tick during which it happened (ticks run: after the last)"},
        "kind": _STR,
        "reason": _STR,
        "cause": {"type": ["string", "null"], "description": "the typed reason (a hold, or why the run ended)"},
        "robots": {"type": "array", "items": _STR},
        "level": _STR,
        "data": {"type": "object"},
    },
}

POSE_FRAME_SCHEMA = {
    "title": "fleetctl.PoseFrame",
    "description": "The pose frame a tick used, as the pose source delivered it (control frame; "
    "times host monotonic ns; a non-finite coordinate is null)",
    "type": "object",
    "required": ["tick", "capture_ns", "receive_ns", "frame_number", "latency", "bodies"],
    "properties": {
        "tick": _INT,
        "capture_ns": _INT,
        "receive_ns": _INT,
        "frame_number": _INT,
        "latency": {"type": "object", "additionalProperties": _NUM, "description": "s"},
        "bodies": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["name", "x", "y", "theta", "valid"],
                "properties": {"name": _STR, "x": _NUM_OR_NULL, "y": _NUM_OR_NULL, "theta": _NUM_OR_NULL, "valid": _BOOL},
            },
        },
    },
}

TIMING_SCHEMA = {
    "title": "fleetctl.LoopTiming",
    "type": "object",
    "required": ["tick", "t_ns", "now_ns", "lateness_s", "compute_s", "dropped"],
    "properties": {
        "tick": _INT,
        "t_ns": {"type": "integer", "description": "the tick's deadline, clock ns"},
        "now_ns": {"type": "integer", "description": "clock ns at which the tick's work started"},
        "lateness_s": {"type": "number", "description": "start − deadline, s"},
        "compute_s": {"type": "number", "description": "the tick's work time, s"},
        "dropped": {"type": "integer", "description": "records the recorder dropped so far"},
        "send_failed": {"type": "array", "items": {"type": "string"}, "description": "robots whose send raised"},
    },
}

_LINK = {
    "type": "object",
    "required": ["id", "connected", "lost", "link_age_s", "odometry", "wheel_velocities", "battery_v", "stalled",
                 "motors_enabled", "detail"],
    "properties": {
        "id": _STR,
        "connected": _BOOL,
        "lost": _BOOL,
        "link_age_s": {"type": ["number", "null"], "description": "s since the robot's last message (null: never)"},
        "odometry": {"type": ["object", "null"], "description": "x, y (m), theta (rad), the robot's odometry frame"},
        "wheel_velocities": {"type": ["object", "null"], "description": "left, right, m/s"},
        "battery_v": {"type": ["number", "null"], "description": "V"},
        "stalled": _BOOL,
        "motors_enabled": _BOOL,
        "detail": _STR,
    },
}

STATUS_SCHEMA = {
    "title": "fleetctl.Status",
    "type": "object",
    "required": ["t", "tick", "links", "source"],
    "properties": {
        "t": {"type": "number", "description": "s since start"},
        "tick": _INT,
        "links": {"type": "array", "items": _LINK},
        "source": {"type": "object", "description": "the pose source's counters"},
    },
}

#: topic → (schema name, schema) of every channel a recording holds.
CHANNELS: dict[str, tuple[str, dict]] = {
    STATE_TOPIC: ("fleetctl.FleetState", FLEET_STATE_SCHEMA),
    POSES_TOPIC: ("fleetctl.PoseFrame", POSE_FRAME_SCHEMA),
    TIMING_TOPIC: ("fleetctl.LoopTiming", TIMING_SCHEMA),
    STATUS_TOPIC: ("fleetctl.Status", STATUS_SCHEMA),
    EVENTS_TOPIC: ("fleetctl.Event", EVENT_SCHEMA),
    LOG_TOPIC: ("foxglove.Log", foxglove.SCHEMAS["foxglove.Log"]),
    TF_TOPIC: ("foxglove.FrameTransforms", foxglove.SCHEMAS["foxglove.FrameTransforms"]),
    SCENE_TOPIC: ("foxglove.SceneUpdate", foxglove.SCHEMAS["foxglove.SceneUpdate"]),
    ROBOTS_TOPIC: ("foxglove.SceneUpdate", foxglove.SCHEMAS["foxglove.SceneUpdate"]),
    REFERENCE_TOPIC: ("foxglove.SceneUpdate", foxglove.SCHEMAS["foxglove.SceneUpdate"]),
    FRONT_TOPIC: ("foxglove.PosesInFrame", foxglove.SCHEMAS["foxglove.PosesInFrame"]),
}

#: The RobotStatus fields the safety gate reads: a change of any is recorded at once.
GATE_STATUS_FIELDS = ("connected", "lost", "battery_v", "stalled", "motors_enabled")

_COMPRESSION = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}


def default_path(directory: str | Path = "logs") -> Path:
    """``logs/<UTC timestamp>.mcap``."""
    stamp = datetime.now(UTC).strftime("%Y-%m-%dT%H-%M-%S")
    return Path(directory) / f"{stamp}.mcap"


@dataclass
class RecorderStats:
    """What the recorder did: records written and dropped, and its writer thread's CPU time (s)."""

    written: int = 0
    dropped: int = 0
    writer_cpu_s: float = 0.0
    finished: bool = False


class Recorder(Sink):
    """Loop sink writing an MCAP file on a background thread.

    :param path: the MCAP file to write (its folder is created).
    :param queue_size: records the loop may hand over before the writer catches up.
    :param chunk_size: bytes of messages per chunk at most (before compression).
    :param flush_s: wall-clock s between chunk closes and file flushes (bounds crash loss).
    :param visual_hz: rate of the Foxglove scene, transform and front-point channels, Hz.
    :param status_hz: rate of link and pose-source status, Hz.
    :param compression: ``zstd``, ``lz4`` or ``none`` (Foxglove reads all three).
    :param when_full: what a tick does when the queue is full: ``drop`` the record (and
        count it), ``wait`` for room, or ``auto``: drop while the loop's clock keeps pace
        with the wall clock (a real-time run never blocks), wait when it runs well ahead
        of it (a simulated dry run, where waiting delays no robot).
    """

    def __init__(
        self,
        path: str | Path,
        queue_size: int = 4096,
        chunk_size: int = 512 * 1024,
        flush_s: float = 0.25,
        visual_hz: float = 20.0,
        status_hz: float = 10.0,
        compression: str = "zstd",
        when_full: str = "auto",
    ):
        if when_full not in ("auto", "drop", "wait"):
            raise ValueError(f"when_full must be auto, drop or wait, not {when_full!r}")
        self.when_full = when_full
        self.path = Path(path)
        self.stats = RecorderStats()
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._overflow: deque = deque()  # events are never dropped: they wait here
        self._options = dict(
            chunk_size=chunk_size, flush_s=flush_s, visual_hz=visual_hz, status_hz=status_hz,
            compression=_COMPRESSION[compression],
        )
        self._thread: threading.Thread | None = None
        self._ticks = 0  # ticks handed over so far, to stamp events with their tick
        self._origin: tuple[int, int] | None = None  # (clock ns, wall ns) of the first tick

    @property
    def dropped(self) -> int:
        return self.stats.dropped

    @property
    def written(self) -> int:
        return self.stats.written

    # -------------------------------------------------------------- loop side

    def on_start(self, info: RunInfo) -> None:
        """Open the file and write its header, config and metadata; start the writer."""
        session = _Session(self.path, info, self.stats, **self._options)
        self._thread = threading.Thread(
            target=session.drain, args=(self._queue, self._overflow), name="fleetctl-recorder", daemon=True
        )
        self._thread.start()
        self._put_event(Event(0.0, EventKind.START, _start_reason(info), data={"by": "recorder"}))

    def on_tick(self, record: TickRecord) -> None:
        """Hand the record over: O(1); a full queue drops it (see ``when_full``)."""
        item = ("tick", record, self._ticks)
        self._ticks += 1
        if self._origin is None:
            self._origin = (record.now_ns, time.monotonic_ns())
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            if not (self._may_wait(record.now_ns) and self._wait_put(item)):
                self.stats.dropped += 1

    def _may_wait(self, now_ns: int) -> bool:
        if self.when_full != "auto":
            return self.when_full == "wait"
        return _runs_ahead(self._origin, now_ns)

    def _wait_put(self, item: tuple, timeout_s: float = 10.0) -> bool:
        try:
            self._queue.put(item, timeout=timeout_s)
            return True
        except queue.Full:  # the writer is stuck: drop rather than hang the run
            return False

    def on_event(self, event: Event) -> None:
        if self._thread is not None:
            self._put_event(event)

    def on_stop(self, ending: Ending) -> None:
        reason = str(ending)
        """Finish the file (summary and index) after the last record; waits up to 10 s."""
        if self._thread is None:
            return
        try:
            self._queue.put(("stop", reason, self._ticks), timeout=5.0)
        except queue.Full:
            log.error("recorder queue stuck; the file is closed without its last records", path=str(self.path))
        self._thread.join(timeout=10.0)
        if self._thread.is_alive():
            log.error("recorder did not finish in 10 s", path=str(self.path))
        self._thread = None

    def _put_event(self, event: Event) -> None:
        try:
            self._queue.put_nowait(("event", event, self._ticks))
        except queue.Full:
            self._overflow.append(("event", event, self._ticks))  # deque.append never blocks


def _start_reason(info: RunInfo) -> str:
    mode = "dry run" if info.dry_run else "lab run"
    return (
        f"{mode} of {info.fleet.name}: {len(info.ids)} robots at {1.0 / info.period_s:g} Hz, "
        f"poses {info.pose_source}, links {info.robot_link}"
    )


#: Records queued behind the writer beyond which a real-time run's writer skips the
#: Foxglove view to catch up (the fleetctl channels are always complete).
_SHED_BACKLOG = 50


def _runs_ahead(origin: tuple[int, int], now_ns: int) -> bool:
    """Whether the loop's clock has run well ahead of the wall clock since ``origin``
    (clock ns, wall ns): a simulated clock, where waiting delays no robot."""
    clock_s = (now_ns - origin[0]) * 1e-9
    wall_s = (time.monotonic_ns() - origin[1]) * 1e-9
    return clock_s > 2.0 * wall_s + 1.0


def _every(rate_hz: float, target_hz: float) -> int:
    """Decimation: write one tick in this many to get about ``target_hz``."""
    return max(1, round(rate_hz / target_hz)) if target_hz > 0 else 0


class _Session:
    """The writer side: one MCAP file, written only from the recorder's thread."""

    def __init__(self, path: Path, info: RunInfo, stats: RecorderStats, *, chunk_size: int, flush_s: float,
                 visual_hz: float, status_hz: float, compression: CompressionType):
        self.info, self.stats, self.flush_s = info, stats, flush_s
        fleet = info.fleet
        rate = 1.0 / info.period_s
        self.visual_every, self.status_every = _every(rate, visual_hz), _every(rate, status_hz)
        self.reference_every = _every(rate, 1.0)
        self.l = np.array([fleet.limit(fleet.robot(rid), "l") for rid in info.ids])
        path.parent.mkdir(parents=True, exist_ok=True)
        self.file = path.open("wb")
        self.writer = Writer(self.file, chunk_size=chunk_size, compression=compression)
        self.writer.start(profile="", library=f"fleetctl {__version__}")
        self.channels = {topic: self._channel(topic, *spec) for topic, spec in CHANNELS.items()}
        self._write_config(visual_hz, status_hz)
        self.writer.flush()
        self.reference_path = _reference_path(fleet)
        self.t0_ns: int | None = None
        self.pending: list[tuple[Event, int]] = []  # events before the first tick's time is known
        self.link_flags: tuple | None = None
        self.stopped: tuple | None = None  # the robots as last drawn
        self.cached: dict[str, bytes] = {}  # constant messages, encoded once
        self.seen_dropped = 0
        self.origin: tuple[int, int] | None = None  # (clock ns, wall ns) of the first tick
        self.encode = json.JSONEncoder(separators=(",", ":"), default=json_value).encode

    # -------------------------------------------------------------- setup

    def _channel(self, topic: str, name: str, schema: dict) -> int:
        sid = self.writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
        return self.writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)

    def _write_config(self, visual_hz: float, status_hz: float) -> None:
        info, w = self.info, self.writer
        if info.fleet_text:
            w.add_attachment(info.start_ns, info.start_ns, FLEET_YAML, "application/yaml", info.fleet_text.encode())
        resolved = json.dumps(info.fleet.model_dump(mode="json"), indent=2).encode()
        w.add_attachment(info.start_ns, info.start_ns, FLEET_RESOLVED, "application/json", resolved)
        w.add_metadata("fleetctl", {
            "version": __version__,
            "fleet": info.fleet.name,
            "robots": ",".join(info.ids),
            "roles": ",".join(info.roles),
            "pose_source": info.pose_source,
            "robot_link": info.robot_link,
            "dry_run": str(info.dry_run).lower(),
            "rate_hz": repr(1.0 / info.period_s),
            "start_ns": str(info.start_ns),
            "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
            "host": socket.gethostname(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "pid": str(os.getpid()),
            "command": " ".join(sys.argv),
            "visual_hz": repr(visual_hz),
            "status_hz": repr(status_hz),
        })

    # -------------------------------------------------------------- the thread

    def drain(self, items: queue.Queue, overflow: deque) -> None:
        """Write queued records until the stop item; always finishes the file."""
        cpu0, reason = time.thread_time(), "recorder failed"
        last_flush = time.monotonic()
        try:
            while True:
                try:
                    kind, payload, tick = items.get(timeout=self.flush_s)
                except queue.Empty:
                    kind = None
                while overflow:
                    self.event(*overflow.popleft()[1:])
                if kind == "stop":
                    reason = payload
                    break
                if kind == "tick":
                    self.tick(payload, visual=self._keeps_up(payload, items))
                elif kind == "event":
                    self.event(payload, tick)
                if time.monotonic() - last_flush >= self.flush_s:
                    self.writer.flush()  # close the chunk: a crash now loses at most flush_s
                    last_flush = time.monotonic()
        except Exception:
            log.exception("recording failed", path=str(self.file.name))
        finally:
            self.finish(reason, time.thread_time() - cpu0)

    def _keeps_up(self, rec: TickRecord, items: queue.Queue) -> bool:
        """False when a real-time run's writer is behind: it then skips the Foxglove view."""
        if self.origin is None:
            self.origin = (rec.now_ns, time.monotonic_ns())
        return items.qsize() < _SHED_BACKLOG or _runs_ahead(self.origin, rec.now_ns)

    def finish(self, reason: str, cpu_s: float) -> None:
        for event, tick in self.pending:
            self._write_event(event, tick, self.info.start_ns)
        self.stats.writer_cpu_s = cpu_s
        try:
            self.writer.add_metadata("recording", {
                "written": str(self.stats.written),
                "dropped": str(self.stats.dropped),
                "stop_reason": reason,
                "writer_cpu_s": f"{cpu_s:.3f}",
            })
            self.writer.finish()
        finally:
            self.file.close()
            self.stats.finished = True

    # -------------------------------------------------------------- messages

    def _add(self, topic: str, t_ns: int, message: dict | bytes) -> None:
        data = message if isinstance(message, bytes) else self.encode(message).encode()
        self.writer.add_message(self.channels[topic], t_ns, data, t_ns)
        self.stats.written += 1

    def tick(self, rec: TickRecord, visual: bool = True) -> None:
        """Write a tick's messages; ``visual`` False skips the Foxglove view (when behind)."""
        if self.t0_ns is None:
            self.t0_ns = rec.t_ns  # the loop's start: tick 0's deadline
            for event, tick in self.pending:
                self._write_event(event, tick, self.t0_ns)
            self.pending.clear()
        t = rec.t_ns
        self._add(STATE_TOPIC, t, fleet_state(rec, self.info))
        if rec.frame is not None:
            self._add(POSES_TOPIC, t, pose_frame_message(rec.tick, rec.frame))
        self._add(TIMING_TOPIC, t, {
            "tick": rec.tick, "t_ns": rec.t_ns, "now_ns": rec.now_ns, "lateness_s": rec.lateness_s,
            "compute_s": rec.compute_s, "dropped": self.stats.dropped, "send_failed": list(rec.send_failed),
        })
        self._status(rec)
        if visual and self.visual_every and rec.tick % self.visual_every == 0:
            self._visual(rec)
        if visual:
            self._scene_constants(rec)
        self._note_drops(t)

    def _status(self, rec: TickRecord) -> None:
        # Written on any change of what the safety gate reads, so a replay can rebuild
        # every tick's gate input from the decimated channel.
        flags = tuple(tuple(getattr(s, f) for f in GATE_STATUS_FIELDS) for s in rec.link_status.values())
        due = self.status_every and rec.tick % self.status_every == 0
        if due or flags != self.link_flags:
            self.link_flags = flags
            self._add(STATUS_TOPIC, rec.t_ns, status_message(rec))

    def _visual(self, rec: TickRecord) -> None:
        info, t = self.info, rec.t_ns
        self._add(TF_TOPIC, t, foxglove.frame_transforms(t, info.ids, rec.pose))
        self._add(FRONT_TOPIC, t, foxglove.poses_in_frame(t, rec.front, rec.pose[:, 2]))
        self._add(SCENE_TOPIC, t, foxglove.scene_update(t, info.roles, rec.front, rec.target, rec.ref_p))

    def _scene_constants(self, rec: TickRecord) -> None:
        """The robots (frame-locked: redrawn when one stops or resumes) and the planned
        reference path, sent again every second so that a seek in Foxglove finds them."""
        t, info = rec.t_ns, self.info
        stopped = tuple(bool(s) for s in rec.stopped)
        scheduled = self.reference_every and rec.tick % self.reference_every == 0
        if stopped != self.stopped:
            self.stopped = stopped
            update = foxglove.robots_update(t, info.ids, info.roles, self.l, stopped)
            self.cached[ROBOTS_TOPIC] = self.encode(update).encode()
            self._add(ROBOTS_TOPIC, t, self.cached[ROBOTS_TOPIC])
        elif scheduled:
            self._add(ROBOTS_TOPIC, t, self.cached[ROBOTS_TOPIC])
        if scheduled and len(self.reference_path):
            if REFERENCE_TOPIC not in self.cached:
                update = foxglove.reference_update(t, self.reference_path)
                self.cached[REFERENCE_TOPIC] = self.encode(update).encode()
            self._add(REFERENCE_TOPIC, t, self.cached[REFERENCE_TOPIC])

    def _note_drops(self, t_ns: int) -> None:
        dropped = self.stats.dropped
        if dropped > self.seen_dropped:
            text = f"recorder: queue full, {dropped - self.seen_dropped} record(s) dropped ({dropped} in all)"
            self._add(LOG_TOPIC, t_ns, foxglove.log(t_ns, "warning", text))
            self.seen_dropped = dropped

    def event(self, event: Event, tick: int) -> None:
        if self.t0_ns is None:
            self.pending.append((event, tick))
        else:
            self._write_event(event, tick, self.t0_ns)

    def _write_event(self, event: Event, tick: int, t0_ns: int) -> None:
        t_ns = t0_ns + round(event.t * 1e9)
        self._add(EVENTS_TOPIC, t_ns, {
            **event.to_dict(), "tick": tick, "data": dict(event.data),
        })
        robots = f" [{', '.join(event.robots)}]" if event.robots else ""
        self._add(LOG_TOPIC, t_ns, foxglove.log(t_ns, event.level, f"{event.kind}: {event.reason}{robots}"))


# ------------------------------------------------------------------ message builders


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def pose_frame_message(tick: int, frame: Any) -> dict:
    """``fleetctl.PoseFrame`` of the frame a tick used (every body, as delivered)."""
    return {
        "tick": tick,
        "capture_ns": int(frame.capture_ns),
        "receive_ns": int(frame.receive_ns),
        "frame_number": int(frame.frame_number),
        "latency": {k: float(v) for k, v in frame.latency.items()},
        "bodies": [
            {"name": name, "x": _finite(b.x), "y": _finite(b.y), "theta": _finite(b.theta), "valid": bool(b.valid)}
            for name, b in frame.bodies.items()
        ],
    }


def status_message(rec: TickRecord) -> dict:
    """``fleetctl.Status`` of a tick: each link's RobotStatus and the pose source's counters."""
    links = []
    for rid, s in rec.link_status.items():
        odo, wheels = s.odometry, s.wheel_velocities
        links.append({
            "id": rid,
            "connected": bool(s.connected),
            "lost": bool(s.lost),
            "link_age_s": _finite(s.link_age_s),
            "odometry": None if odo is None else {"x": float(odo[0]), "y": float(odo[1]), "theta": float(odo[2])},
            "wheel_velocities": None if wheels is None else {"left": float(wheels[0]), "right": float(wheels[1])},
            "battery_v": None if s.battery_v is None else float(s.battery_v),
            "stalled": bool(s.stalled),
            "motors_enabled": bool(s.motors_enabled),
            "detail": str(s.detail),
        })
    return {"t": rec.t, "tick": rec.tick, "links": links, "source": dict(rec.source_status)}


def _reference_path(fleet: Any, step_s: float = 0.1, max_points: int = 2000) -> np.ndarray:
    """m(t) sampled over the run (its duration, else one lap, else 60 s), k×2 in m."""
    horizon = fleet.duration_s or getattr(fleet.trajectory, "period", None) or 60.0
    ts = np.linspace(0.0, horizon, min(max_points, int(horizon / step_s) + 1))
    return np.array([trajectory_point(fleet.trajectory, float(t)).p for t in ts])


