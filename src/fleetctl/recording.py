"""MCAP recording of a run: one ``/fleet/state`` message per tick, events, the fleet file.

The loop hands records to a writer thread through a bounded queue and never blocks on
it: when the queue is full the record is dropped and the drop counted. Chunks are small
and flushed, so a killed process leaves a file whose complete chunks can be read.
"""

from __future__ import annotations

import json
import queue
import threading
from datetime import UTC, datetime
from pathlib import Path

import structlog
from mcap.writer import CompressionType, Writer

from fleetctl import __version__
from fleetctl.records import FLEET_STATE_SCHEMA, Event, RunInfo, TickRecord, fleet_state

log = structlog.get_logger(__name__)

STATE_TOPIC = "/fleet/state"
EVENTS_TOPIC = "/fleet/events"

_EVENT_SCHEMA = {
    "title": "fleetctl.Event",
    "type": "object",
    "required": ["t", "kind", "reason", "robots", "level"],
    "properties": {
        "t": {"type": "number"},
        "kind": {"type": "string"},
        "reason": {"type": "string"},
        "robots": {"type": "array", "items": {"type": "string"}},
        "level": {"type": "string"},
        "data": {"type": "object"},
    },
}


def default_path(directory: str | Path = "logs") -> Path:
    """``logs/<UTC timestamp>.mcap``."""
    stamp = datetime.now(UTC).strftime("%Y-%m-%dT%H-%M-%S")
    return Path(directory) / f"{stamp}.mcap"


class Recorder:
    """Loop sink writing an MCAP file on a background thread."""

    def __init__(self, path: str | Path, queue_size: int = 4096, chunk_size: int = 64 * 1024):
        self.path = Path(path)
        self.dropped = 0
        self.written = 0
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._chunk_size = chunk_size
        self._thread: threading.Thread | None = None
        self._info: RunInfo | None = None

    # -------------------------------------------------------------- loop side

    def on_start(self, info: RunInfo) -> None:
        self._info = info
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file, chunk_size=self._chunk_size, compression=CompressionType.NONE)
        self._writer.start(profile="", library=f"fleetctl {__version__}")
        self._state = self._channel(STATE_TOPIC, "fleetctl.FleetState", FLEET_STATE_SCHEMA)
        self._events = self._channel(EVENTS_TOPIC, "fleetctl.Event", _EVENT_SCHEMA)
        self._writer.add_attachment(info.start_ns, info.start_ns, "fleet.yaml", "application/yaml", info.fleet_text.encode())
        self._writer.add_metadata(
            "fleetctl",
            {
                "version": __version__,
                "fleet": info.fleet.name,
                "pose_source": info.pose_source,
                "robot_link": info.robot_link,
                "dry_run": str(info.dry_run).lower(),
            },
        )
        self._thread = threading.Thread(target=self._drain, name="fleetctl-recorder", daemon=True)
        self._thread.start()

    def on_tick(self, record: TickRecord) -> None:
        self._put((self._state, record.t_ns, record))

    def on_event(self, event: Event) -> None:
        if self._info is None:
            return
        t_ns = self._info.start_ns + int(event.t * 1e9)
        self._put((self._events, t_ns, event))

    def on_stop(self, reason: str) -> None:
        if self._thread is None:
            return
        self._queue.put(None)  # the writer finishes the file after the last record
        self._thread.join(timeout=10.0)
        self._thread = None

    def _put(self, item) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    # -------------------------------------------------------------- writer side

    def _channel(self, topic: str, name: str, schema: dict) -> int:
        sid = self._writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
        return self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)

    def _drain(self) -> None:
        try:
            while (item := self._queue.get()) is not None:
                channel, t_ns, payload = item
                if isinstance(payload, TickRecord):
                    data = fleet_state(payload, self._info)
                else:
                    data = {
                        "t": payload.t,
                        "kind": payload.kind,
                        "reason": payload.reason,
                        "robots": list(payload.robots),
                        "level": payload.level,
                        "data": payload.data,
                    }
                self._writer.add_message(channel, t_ns, json.dumps(data).encode(), t_ns)
                self.written += 1
                if self._queue.empty():
                    self._file.flush()
        except Exception:
            log.exception("recording failed", path=str(self.path))
        finally:
            self._writer.add_metadata("recording", {"dropped": str(self.dropped), "written": str(self.written)})
            self._writer.finish()
            self._file.close()
