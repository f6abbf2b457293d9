"""MCAP recording of a run, written by the Foxglove SDK: what a lab needs to audit, view
and re-run a session.

The channels are those of :mod:`fleetctl.sinks.channels` (the same as the live view's).
Attachments: ``fleet.yaml`` (the file as loaded) and ``fleet.resolved.json`` (the
validated config, limits overrides applied). Metadata ``fleetctl`` (version, host,
adapters, rates) at the start and ``recording`` (written, dropped, stop reason, the
writer's CPU time) at the end.

Off the loop's interpreter: the loop only packs the tick's numbers; a child process
(:mod:`fleetctl.sinks.handover`) encodes them and hands the bytes to the SDK's writer,
whose compression and file writes run in native code. Crash survival: the writer closes its chunk and flushes
the file every ``flush_s`` (0.25 s) of wall time, so a SIGKILL loses at most that and what
is queued; every complete chunk stays readable (``fleetctl replay`` reads up to the break).
"""

from __future__ import annotations

import json
import os
import platform
import socket
import sys
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import foxglove
import structlog
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from fleetctl import __version__
from fleetctl.reasons import EventKind
from fleetctl.records import Event, RunInfo, TickRecord
from fleetctl.sinks.channels import (  # noqa: F401  (the topics are the recorder's public names)
    CHANNELS,
    EVENTS_TOPIC,
    FRONT_TOPIC,
    GATE_STATUS_FIELDS,
    JSON_CHANNELS,
    LOG_TOPIC,
    METRICS_TOPIC,
    POSES_TOPIC,
    REFERENCE_TOPIC,
    ROBOTS_TOPIC,
    SCENE_TOPIC,
    STATE_TOPIC,
    STATUS_TOPIC,
    TF_TOPIC,
    TIMING_TOPIC,
    FleetChannels,
    StatusSchedule,
    pose_frame_message,
    status_message,
)
from fleetctl.sinks.handover import ChildSink
from fleetctl.sinks.packed import TickBatch
from fleetctl.sinks.worker import SHED_BACKLOG, QueuedSink, Work, WorkerStats  # noqa: F401

log = structlog.get_logger(__name__)

FLEET_YAML = "fleet.yaml"
FLEET_RESOLVED = "fleet.resolved.json"

_COMPRESSION = {"none": None, "lz4": MCAPCompression.Lz4, "zstd": MCAPCompression.Zstd}
#: zstd at level 1: on a run's messages a third of the CPU of the SDK's default level, and
#: files no larger (measured with benchmarks/bench_recorder.py's runs: 1.13 vs 1.24 kB a
#: tick at N = 8).
_LEVEL = {"zstd": 1}

#: Kept for callers of the former name.
RecorderStats = WorkerStats


def default_path(directory: str | Path = "logs") -> Path:
    """``logs/<UTC timestamp>.mcap``."""
    stamp = datetime.now(UTC).strftime("%Y-%m-%dT%H-%M-%S")
    return Path(directory) / f"{stamp}.mcap"


class _Options:
    """The recorder's file options, checked where they are given."""

    def __init__(self, path: str | Path, chunk_size: int = 512 * 1024, flush_s: float = 0.25,
                 visual_hz: float = 20.0, status_hz: float = 10.0, compression: str = "zstd"):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, not {compression!r}")
        self.path = Path(path)
        self.options = dict(chunk_size=chunk_size, flush_s=flush_s, visual_hz=visual_hz, status_hz=status_hz,
                            compression=compression)


class Recorder(ChildSink):
    """Loop sink writing an MCAP file from a child process (see :mod:`fleetctl.sinks.handover`):
    the loop packs each tick's numbers, the child encodes, compresses and writes.

    :param path: the MCAP file to write (its folder is created; an existing file is replaced).
    :param queue_size: ticks the loop may hand over before the writer catches up.
    :param chunk_size: bytes of messages per chunk at most (before compression).
    :param flush_s: wall-clock s between chunk closes and file flushes (bounds crash loss).
    :param visual_hz: rate of the Foxglove scene, transform, front-point and metrics channels, Hz.
    :param status_hz: rate of link and pose-source status, Hz.
    :param compression: ``zstd`` (level 1), ``lz4`` or ``none`` (Foxglove reads all three).
    :param when_full: see :class:`~fleetctl.sinks.worker.QueuedSink`.
    """

    thread_name = "fleetctl-recorder"

    def __init__(self, path: str | Path, queue_size: int = 4096, when_full: str = "auto", **options: Any):
        super().__init__(queue_size=queue_size, when_full=when_full)
        self._file = _Options(path, **options)
        self.path = self._file.path

    def on_start(self, info: RunInfo) -> None:
        """Start the writer (the file is open when this returns) and record the start."""
        rate = 1.0 / info.period_s
        self._schedule = StatusSchedule(rate, self._file.options["status_hz"])
        super().on_start(info)
        self.on_event(Event(0.0, EventKind.START, _start_reason(info), data={"by": "recorder"}))

    def _work_args(self, info: RunInfo) -> tuple:
        return (open_session, self.path, info, self._file.options)

    def _status_due(self, rec: TickRecord) -> bool:
        return self._schedule.due(rec)


class ThreadRecorder(QueuedSink):
    """The same recording written by a thread of the loop's process (:class:`QueuedSink`):
    no child to start, at the price of sharing the interpreter with the loop."""

    thread_name = "fleetctl-recorder"

    def __init__(self, path: str | Path, queue_size: int = 4096, when_full: str = "auto", **options: Any):
        super().__init__(queue_size=queue_size, when_full=when_full)
        self._file = _Options(path, **options)
        self.path = self._file.path

    def on_start(self, info: RunInfo) -> None:
        """Open the file and write its config and metadata; start the writer."""
        super().on_start(info)
        self._put_event(Event(0.0, EventKind.START, _start_reason(info), data={"by": "recorder"}))

    def _open(self, info: RunInfo) -> Work:
        return _Session(self.path, info, self.stats, **self._file.options)


def open_session(path: Path, info: RunInfo, options: dict) -> tuple[Work, int]:
    """The recorder's work in its child process: the open file and the fleet's size."""
    return _Session(path, info, WorkerStats(), **options), len(info.ids)


def _start_reason(info: RunInfo) -> str:
    mode = "dry run" if info.dry_run else "lab run"
    return (
        f"{mode} of {info.fleet.name}: {len(info.ids)} robots at {1.0 / info.period_s:g} Hz, "
        f"poses {info.pose_source}, links {info.robot_link}"
    )


class _Session(Work):
    """The writer side: one MCAP file, written only from the recorder's thread."""

    batch_s = 0.1  # at most 0.1 s of ticks gather behind a real-time loop (less than flush_s)

    def __init__(self, path: Path, info: RunInfo, stats: WorkerStats, *, chunk_size: int, flush_s: float,
                 visual_hz: float, status_hz: float, compression: str):
        self.info, self.stats, self.idle_s = info, stats, flush_s
        path.parent.mkdir(parents=True, exist_ok=True)
        self.context = foxglove.Context()  # this file's channels only
        options = MCAPWriteOptions(compression=_COMPRESSION[compression], chunk_size=chunk_size, profile="",
                                   compression_level=_LEVEL.get(compression, 0),
                                   compression_threads=0)  # compress on this thread: the loop keeps its core
        self.writer = foxglove.open_mcap(path, allow_overwrite=True, context=self.context, writer_options=options)
        self.channels = FleetChannels(self.context, info, visual_hz=visual_hz, status_hz=status_hz)
        self._write_config(visual_hz, status_hz)
        self.writer.flush()

    def _write_config(self, visual_hz: float, status_hz: float) -> None:
        info, w = self.info, self.writer
        wall_ns = time.time_ns()
        if info.fleet_text:
            w.attach(log_time=max(0, info.start_ns), create_time=wall_ns, name=FLEET_YAML,
                     media_type="application/yaml", data=info.fleet_text.encode())
        resolved = json.dumps(info.fleet.model_dump(mode="json"), indent=2).encode()
        w.attach(log_time=max(0, info.start_ns), create_time=wall_ns, name=FLEET_RESOLVED,
                 media_type="application/json", data=resolved)
        w.write_metadata("fleetctl", {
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
            "writer_pid": str(os.getpid()),
            "command": " ".join(sys.argv),
            "visual_hz": repr(visual_hz),
            "status_hz": repr(status_hz),
            "foxglove_sdk": _sdk_version(),
        })

    def ticks(self, batch: TickBatch, visual: Any, status: Sequence[bool | None]) -> None:
        self.channels.ticks(batch, visual, status)
        self.stats.written = self.channels.written

    def event(self, event: Event, tick: int) -> None:
        self.channels.event(event, tick)
        self.stats.written = self.channels.written

    def idle(self) -> None:
        self.writer.flush()  # close the chunk: a crash now loses at most flush_s

    def finish(self, reason: str, cpu_s: float) -> None:
        try:
            self.channels.flush_pending()
            self.stats.written = self.channels.written
            self.writer.write_metadata("recording", {
                "written": str(self.stats.written),
                "dropped": str(self.stats.dropped),
                "stop_reason": reason,
                "writer_cpu_s": f"{cpu_s:.3f}",
            })
        finally:
            self.writer.close()


def _sdk_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("foxglove-sdk")
    except PackageNotFoundError:  # pragma: no cover - an unpackaged build
        return "?"
