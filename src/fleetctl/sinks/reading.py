"""The one reader of a recording: up to a break if the run was killed, every fleetctl
channel decoded (protobuf with the schema the file declares, or the JSON of former
recordings), Foxglove's own channels counted. ``fleetctl replay`` audits what it returns,
and the replay pose source (``fleetctl.read_recording``) takes its frames.

    rec = read_recording("logs/2026-12-12T10-31-02.mcap")
    rec.complete, rec.truncation        # summary present? why reading stopped
    rec.states[0]["robots"][0]["v"]     # tick 0's FleetState, as a dict
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Collection
from dataclasses import dataclass, field
from functools import cached_property, partial
from pathlib import Path
from typing import Any

import orjson
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Attachment, Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from fleetctl.config import Fleet, parse_fleet
from fleetctl.errors import FleetError
from fleetctl.sinks.protobuf import message_class
from fleetctl.sinks import schemas

#: What a torn tail can raise while it is parsed (lz4 raises RuntimeError).
_TORN = (McapError, struct.error, ValueError, EOFError, RuntimeError)
try:
    import zstandard

    _TORN += (zstandard.ZstdError,)
except ImportError:  # pragma: no cover - mcap installs it
    pass

#: The length a chunk has on disk while the SDK's writer still fills it.
_OPEN_CHUNK = 2**64 - 1

#: The channels read and decoded, each into its field of a :class:`Recording` (the
#: per-tick ones keyed by tick); the Foxglove ones are only counted.
_FIELDS = {schemas.STATE_TOPIC: "states", schemas.POSES_TOPIC: "frames", schemas.TIMING_TOPIC: "timing",
           schemas.STATUS_TOPIC: "status", schemas.EVENTS_TOPIC: "events"}
DECODED = frozenset(_FIELDS)


class RecordingError(FleetError):
    """A file that is not a readable fleetctl recording."""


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
        for name in (schemas.FLEET_RESOLVED, schemas.FLEET_YAML):
            if name in self.attachments:
                return parse_fleet(self.attachments[name].decode(), f"{self.path}:{name}")[0]
        raise RecordingError(f"{self.path}: no fleet config attached (the file is torn before its config)")

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(r["id"] for r in self.states[self.ticks[0]]["robots"])

    @property
    def roles(self) -> tuple[str, ...]:
        return tuple(r["role"] for r in self.states[self.ticks[0]]["robots"])

    @property
    def run_metadata(self) -> dict[str, str]:
        return self.metadata.get("fleetctl", {})


def read_recording(path: str | Path, topics: Collection[str] = DECODED) -> Recording:
    """Read a recording record by record, decoding the channels of ``topics``; a torn tail
    ends the reading and is reported.

    :raises RecordingError: not an MCAP file, or (reading every channel) no tick could be read.
    """
    path = Path(path)
    rec = Recording(path=path, size_bytes=path.stat().st_size)
    with path.open("rb") as f:
        try:
            _read_records(StreamReader(f, validate_crcs=True).records, rec, topics)
        except InvalidMagic as exc:
            raise RecordingError(f"{path}: not an MCAP file ({exc})") from None
        except _TORN as exc:
            rec.truncation = _torn(f.tell(), rec.size_bytes, exc)
    rec.events.sort(key=lambda e: (e["t"], e.get("tick", 0)))  # an overflowed event may be written late
    if topics == DECODED and not rec.ticks:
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


def _read_records(records, rec: Recording, topics: Collection[str]) -> None:
    declared: dict[int, Schema] = {}
    channels: dict[int, tuple[str, Any]] = {}  # id → (topic, decoder)
    data_end = False
    for record in records:
        if isinstance(record, Schema):
            declared[record.id] = record
        elif isinstance(record, Channel):
            schema = declared.get(record.schema_id)
            if record.message_encoding == "protobuf" and schema is not None:  # the per-tick channels
                channels[record.id] = (record.topic, reader(schema.name, schema.data))
            else:
                channels[record.id] = (record.topic, partial(decode_message, record.topic))
            rec.channels[record.topic] = schema.name if schema else ""
        elif isinstance(record, Message):
            topic, decode = channels.get(record.channel_id, ("", None))
            rec.counts[topic] = rec.counts.get(topic, 0) + 1
            if topic in topics:
                msg, into = decode(record.data), getattr(rec, _FIELDS[topic])
                if isinstance(into, list):
                    into.append(msg)
                else:
                    into[msg["tick"]] = msg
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


def decode_message(topic: str, data: bytes) -> dict:
    """A JSON message of a fleetctl channel as the readers take it: written by orjson (a
    non-finite number is ``null``) or by the stdlib in recordings of before (``NaN``,
    ``Infinity`` tokens), the nulls that stood for NaN read back as NaN."""
    try:
        msg = orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)
    return _nan_again(topic, msg) if b"null" in data else msg


def _nan_again(topic: str, msg: dict) -> dict:
    """A recording writes a non-finite number as null; where the messages of the former
    format held NaN (a robot never seen, a latency not measured), they are read back as
    NaN, so every reader sees the numbers the loop had. Where null has a meaning of its own
    (a link that never answered, a battery not reported, a coordinate of /fleet/poses), it stays."""
    if topic in (schemas.STATE_TOPIC, schemas.TIMING_TOPIC):
        return _nan(msg)
    if topic == schemas.POSES_TOPIC and isinstance(msg.get("latency"), dict):
        msg["latency"] = _nan(msg["latency"])
    for link in msg.get("links", ()) if topic == schemas.STATUS_TOPIC else ():
        for key in ("odometry", "wheel_velocities"):
            if isinstance(link.get(key), dict):
                link[key] = _nan(link[key])
    return msg


def _nan(node: Any) -> Any:
    """A decoded message (or part of one) with every null read as NaN."""
    if isinstance(node, dict):
        return {k: _nan(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_nan(v) for v in node]
    return math.nan if node is None else node


def reader(schema_name: str, schema: bytes):
    """``decode(data) -> dict`` for a channel of protobuf messages ``schema_name`` declared
    with ``schema`` (its FileDescriptorSet): every field present, a map as a dict, a
    repeated field as a list."""
    cls = message_class(schema_name, schema)
    convert = _converter(cls.DESCRIPTOR)
    return lambda data: convert(cls.FromString(data))


def _converter(descriptor):
    """A function turning a message of ``descriptor`` into a dict (built once per type):
    each field's value as it is (None), or through its conversion."""
    plan = []
    for f in descriptor.fields:
        sub, repeated = f.message_type, _repeated(f)
        if sub is not None and sub.GetOptions().map_entry:
            plan.append((f.name, dict))
        elif sub is not None:
            one = _converter(sub)
            plan.append((f.name, (lambda values, one=one: [one(v) for v in values]) if repeated else one))
        else:
            plan.append((f.name, list if repeated else None))

    def convert(message) -> dict:
        out = {}
        for name, how in plan:
            value = getattr(message, name)
            out[name] = value if how is None else how(value)
        return out

    return convert


def _repeated(field) -> bool:
    repeated = getattr(field, "is_repeated", None)  # protobuf ≥ 6; ``label`` before
    return field.label == field.LABEL_REPEATED if repeated is None else repeated
