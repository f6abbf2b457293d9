"""The writer process: one Foxglove context that writes the run's MCAP file and, with a
live view, serves the same channels on the SDK's WebSocket server.

Started by :class:`~fleetctl.sinks.recorder.Recorder` through :mod:`fleetctl.sinks.child`,
it reads batches of packed ticks from a pipe, encodes each run of ticks at once
(:class:`~fleetctl.sinks.channels.FleetChannels`) and hands the bytes to the SDK, whose
compression, file writes and sockets run in native code. Every ``flush_s`` (0.25 s) of wall
time it closes the file's chunk, so a SIGKILL of both processes loses at most that and what
was queued. If the run's process dies, it reads to the end of the pipe and closes the file.
It imports nothing of the session, the audit, the agents, the command line or an adapter:
what crosses the pipe is plain values (:mod:`fleetctl.sinks.packed`).
"""

from __future__ import annotations

import json
import os
import pickle
import platform
import signal
import socket
import sys
import time
from datetime import UTC, datetime
from importlib.metadata import version
from multiprocessing.connection import Connection
from pathlib import Path

import foxglove
import structlog
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from foxglove.websocket import Capability

from fleetctl import __version__
from fleetctl.records import RunInfo
from fleetctl.sinks.channels import FleetChannels
from fleetctl.sinks.packed import LENGTH, TickBatch, shape_key
from fleetctl.sinks.schemas import FLEET_RESOLVED, FLEET_YAML

log = structlog.get_logger(__name__)

#: compression → the SDK's and its level. zstd at level 1: on a run's messages a third of
#: the CPU of the SDK's default level, and files no larger (1.13 vs 1.24 kB a tick at N = 8,
#: benchmarks/bench_recorder.py).
COMPRESSION = {"none": (None, 0), "lz4": (MCAPCompression.Lz4, 0), "zstd": (MCAPCompression.Zstd, 1)}
#: A real-time run's ticks older than this (wall s) are written without the Foxglove view:
#: the writer is behind and catches up.
BEHIND_S = 0.5
#: Ticks encoded together at most (their arrays stay in the caches).
RUN_MAX = 50


class Writer:
    """The file and the server of one run on one context; ``apply`` takes the pipe's batches.

    :param path: the MCAP file (None: no file, a live view only).
    :param live: (host, port) of the WebSocket server (None: no live view).
    """

    def __init__(self, path: Path | None, live: tuple[str, int] | None, info: RunInfo, *, chunk_size: int,
                 flush_s: float, visual_hz: float, compression: str):
        self.info, self.flush_s, self.dropped = info, flush_s, 0
        self.context = foxglove.Context()
        self.mcap = self.server = None
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            kind, level = COMPRESSION[compression]
            options = MCAPWriteOptions(compression=kind, chunk_size=chunk_size, profile="", compression_level=level,
                                       compression_threads=0)  # compress on this thread: the loop keeps its core
            self.mcap = foxglove.open_mcap(path, allow_overwrite=True, context=self.context, writer_options=options)
        if live is not None:
            self.server = foxglove.start_server(name=f"fleetctl {info.fleet.name}", host=live[0], port=live[1],
                                                context=self.context, capabilities=[Capability.Time])
        self.channels = FleetChannels(self.context, info, visual_hz=visual_hz, only_subscribed=path is None)
        if self.mcap is not None:
            self._write_config(visual_hz)

    def _write_config(self, visual_hz: float) -> None:
        info, w, wall_ns = self.info, self.mcap, time.time_ns()
        for name, media, data in ((FLEET_YAML, "application/yaml", info.fleet_text.encode()),
                                  (FLEET_RESOLVED, "application/json",
                                   json.dumps(info.fleet.model_dump(mode="json"), indent=2).encode())):
            if data:
                w.attach(log_time=max(0, info.start_ns), create_time=wall_ns, name=name, media_type=media, data=data)
        w.write_metadata("fleetctl", {
            "version": __version__, "fleet": info.fleet.name, "robots": ",".join(info.ids),
            "roles": ",".join(info.roles), "pose_source": info.pose_source, "robot_link": info.robot_link,
            "dry_run": str(info.dry_run).lower(), "realtime": str(info.realtime).lower(),
            "rate_hz": repr(1.0 / info.period_s), "start_ns": str(info.start_ns),
            "started_utc": datetime.now(UTC).isoformat(timespec="seconds"), "host": socket.gethostname(),
            "platform": platform.platform(), "python": platform.python_version(), "writer_pid": str(os.getpid()),
            "command": " ".join(sys.argv), "visual_hz": repr(visual_hz), "foxglove_sdk": version("foxglove-sdk"),
        })
        w.flush()

    def apply(self, data: bytes) -> str | None:
        """Log a batch's items, runs of ticks of one shape as a :class:`TickBatch`; the
        stop's reason, if the batch holds it."""
        at, view, run = 0, memoryview(data), []
        try:
            while at < len(data):
                (size,) = LENGTH.unpack_from(data, at)
                kind, *item = pickle.loads(view[at + 4:at + 4 + size])
                at += 4 + size
                if kind == "tick":
                    if run and (len(run) >= RUN_MAX or shape_key(item) != shape_key(run[-1])):
                        self._ticks(run)
                    run.append([*item, None])
                    continue
                if kind == "status":  # the statuses of the tick just before
                    run[-1][-1] = item
                    continue
                self._ticks(run)
                if kind == "event":
                    self.channels.event(*item)
                else:  # the stop, with the drops counted after the last tick handed over
                    self.dropped = item[1]
                    return item[0]
        finally:
            self._ticks(run)
        return None

    def _ticks(self, run: list) -> None:
        if not run:
            return
        batch = TickBatch(len(self.info.ids), run)
        run.clear()
        self.dropped = int(batch.ints[-1, 3])
        visual = True
        if self.info.realtime:  # behind the loop: the fleetctl channels first
            visual = (time.monotonic_ns() - batch.ints[:, 2]) * 1e-9 <= BEHIND_S
        self.channels.ticks(batch, visual)
        if self.server is not None:
            self.server.broadcast_time(max(0, int(batch.ints[-1, 1])))  # the viewer's clock follows the loop's

    def finish(self, reason: str, cpu_s: float) -> None:
        try:
            self.channels.flush_pending()
            if self.mcap is not None:
                self.mcap.write_metadata("recording", {"written": str(self.channels.written),
                                                       "dropped": str(self.dropped), "stop_reason": reason,
                                                       "writer_cpu_s": f"{cpu_s:.3f}"})
                self.mcap.close()
        finally:
            if self.server is not None:
                self.server.stop()


def serve(conn: Connection, replies: Connection) -> None:
    """The writer process's work: open the writer, then apply every batch until the stop
    or the end of the pipe (the run's process died); always closes the file, then reports
    its counts, CPU time and the fleetctl modules it imported."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the run's process decides when to stop
    try:
        path, live, info, options = conn.recv()
        writer = Writer(path, live, info, **options)
    except Exception as exc:  # noqa: BLE001 - reported to the run's process, which raises it
        replies.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    replies.send(("ready", None if writer.server is None else writer.server.port))
    cpu0, stop, last_flush = time.process_time(), None, time.monotonic()
    try:
        while stop is None:
            if conn.poll(writer.flush_s):
                try:
                    stop = writer.apply(conn.recv_bytes())
                except EOFError:
                    break
            if time.monotonic() - last_flush >= writer.flush_s:
                if writer.mcap is not None:
                    writer.mcap.flush()  # close the chunk: a crash now loses at most flush_s
                last_flush = time.monotonic()
    except Exception:  # noqa: BLE001 - logged; the file is still closed below
        log.exception("writer failed")
    finally:
        writer.finish(stop or "the run's process ended without a stop", time.process_time() - cpu0)
        modules = sorted(m for m in sys.modules if m.split(".")[0] in ("fleetctl", "fleetctl_adapters"))
        try:
            replies.send({"written": writer.channels.written, "cpu_s": time.process_time() - cpu0,
                          "modules": modules})
        except OSError:
            pass
