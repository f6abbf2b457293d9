"""Read a recording, up to a break if the run was killed, into per-tick arrays.

    rec = read_recording("logs/2026-12-12T10-31-02.mcap")
    rec.complete, rec.truncation        # summary present? why reading stopped
    series(rec).front                   # every tick's front points (ticks × n × 2)
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Attachment, Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from fleetctl.config import Fleet, parse_fleet
from fleetctl.errors import FleetError
from fleetctl.sinks import protobuf
from fleetctl.records import RunInfo
from fleetctl.sinks.recorder import (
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

#: The length a chunk has on disk while the SDK's writer still fills it.
_OPEN_CHUNK = 2**64 - 1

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
    if str(_OPEN_CHUNK) in str(exc):  # the SDK writes a chunk's length when it closes it
        return (f"the file stops inside the chunk being written (byte {at} of {size}; no summary or footer: "
                "the recorder did not close it)")
    if at >= size:  # the reader ran out of bytes: cut at a record boundary, or inside the last record
        cut = "" if isinstance(exc, EndOfFile) else "; its last record is cut short"
        return f"the file stops at byte {size} with no summary or footer (the recorder did not close it){cut}"
    return f"a torn record ends the file (byte {at} of {size}: {type(exc).__name__} {exc})".replace(" )", ")")


def _read_records(records, rec: Recording) -> None:
    schemas: dict[int, Schema] = {}
    channels: dict[int, tuple[str, Any]] = {}  # id → (topic, decoder)
    data_end = False
    for record in records:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            schema = schemas.get(record.schema_id)
            channels[record.id] = (record.topic, message_decoder(record.topic, record.message_encoding, schema))
            rec.channels[record.topic] = schema.name if schema else ""
        elif isinstance(record, Message):
            _take(rec, *channels.get(record.channel_id, ("", None)), record.data)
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


def _take(rec: Recording, topic: str, decode: Any, data: bytes) -> None:
    rec.counts[topic] = rec.counts.get(topic, 0) + 1
    if topic not in _DECODED:
        return
    msg = decode(data)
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


def message_decoder(topic: str, encoding: str, schema: Schema | None):
    """``decode(data) -> dict`` for a fleetctl channel: protobuf with the schema the file
    declares (the per-tick channels), else JSON (:func:`decode_message`)."""
    if encoding == "protobuf" and schema is not None:
        return protobuf.reader(schema.name, schema.data)
    return lambda data: decode_message(topic, data)


def decode_message(topic: str, data: bytes) -> dict:
    """A JSON message of a fleetctl channel as the readers take it: written by orjson (a
    non-finite number is ``null``) or by the stdlib in recordings of before (``NaN``,
    ``Infinity`` tokens), the nulls that stood for NaN read back as NaN."""
    try:
        msg = orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)
    if b"null" in data and topic in _NAN_AGAIN:
        _NAN_AGAIN[topic](msg)
    return msg


# A recording writes a non-finite number as null; where the messages of the former format
# held NaN (a robot never seen, a latency not measured), they are read back as NaN, so
# every reader sees the numbers the loop had. Where null has a meaning of its own (a link
# that never answered, a battery not reported, a coordinate of /fleet/poses), it stays.


def _nan(x):
    return math.nan if x is None else x


def _state_nan(msg: dict) -> dict:
    ref = msg.get("reference")
    if isinstance(ref, dict):
        msg["reference"] = {k: _nan(v) for k, v in ref.items()}
    for r in msg.get("robots", ()):
        for key, value in r.items():
            if value is None:
                r[key] = math.nan
            elif isinstance(value, dict):
                r[key] = {k: _nan(v) for k, v in value.items()}
    return msg


def _frame_nan(msg: dict) -> dict:
    latency = msg.get("latency")
    if isinstance(latency, dict):
        msg["latency"] = {k: _nan(v) for k, v in latency.items()}
    return msg


def _timing_nan(msg: dict) -> dict:
    for key in ("lateness_s", "compute_s"):
        if key in msg:
            msg[key] = _nan(msg[key])
    return msg


def _status_nan(msg: dict) -> dict:
    for link in msg.get("links", ()):
        for key in ("odometry", "wheel_velocities"):
            if isinstance(link.get(key), dict):
                link[key] = {k: _nan(v) for k, v in link[key].items()}
    return msg


_NAN_AGAIN = {STATE_TOPIC: _state_nan, POSES_TOPIC: _frame_nan, TIMING_TOPIC: _timing_nan, STATUS_TOPIC: _status_nan}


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
    frame_age_s: np.ndarray  # T: the age of the pose frame each tick used (NaN: none recorded)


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
        frame_age_s=np.array([_frame_age(rec.frames.get(k), m["now_ns"]) for k, m in zip(rec.ticks, timing)]),
    )


def _frame_age(frame: dict | None, now_ns: int) -> float:
    """s from the capture of a tick's frame to the tick's start (NaN if none recorded)."""
    if frame is None or frame.get("capture_ns") is None:
        return math.nan
    return (now_ns - int(frame["capture_ns"])) * 1e-9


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
