"""Live view: the run's channels served to Foxglove over the Foxglove WebSocket protocol.

    fleetctl run --dry-run --realtime --live            # ws://127.0.0.1:8765
    fleetctl run --fleet config/lab4.yaml --live 0.0.0.0:8765   # reachable from the lab's network

Foxglove's "Open connection" (Foxglove WebSocket, ``ws://HOST:PORT``) shows the same
channels as a recording (:mod:`fleetctl.sinks.channels`): the arena, robots, front
points, targets, hull and reference path in a 3D panel, every plottable field, the event
log. Nothing is built for a channel no client subscribes to, so a live view nobody
watches costs the writer thread nothing; the loop only ever queues its record, and a
full queue drops it (a viewer never slows a run). The server listens on loopback unless
another address is given: anyone who can reach it sees the session.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import foxglove
import numpy as np
from foxglove.websocket import Capability

from fleetctl.records import Event, RunInfo
from fleetctl.sinks.channels import FleetChannels
from fleetctl.sinks.packed import TickBatch
from fleetctl.sinks.worker import QueuedSink, Work, WorkerStats

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port); the host defaults to loopback.

    :raises ValueError: not a port number in 0–65535 (0: any free port).
    """
    host, sep, port = text.rpartition(":")
    host = host.strip("[]") if sep else DEFAULT_HOST
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"expected [HOST:]PORT, e.g. 8765 or 0.0.0.0:8765, not {text!r}") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"port {number} is not in 0–65535")
    return host or DEFAULT_HOST, number


class LiveView(QueuedSink):
    """Loop sink serving the run's channels on a Foxglove WebSocket server.

    :param host: address to listen on (loopback by default; ``0.0.0.0`` for every interface).
    :param port: TCP port (0: any free one; :attr:`port` tells which once started).
    :param visual_hz: rate of the 3D scene, transforms and metrics, Hz.
    :param status_hz: rate of link and pose-source status, Hz.
    :param queue_size: records queued for the server thread; beyond, records are dropped.
    """

    thread_name = "fleetctl-live"

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, visual_hz: float = 20.0,
                 status_hz: float = 10.0, queue_size: int = 256):
        super().__init__(queue_size=queue_size, when_full="drop")
        self.host, self.requested_port = host, port
        self.visual_hz, self.status_hz = visual_hz, status_hz
        self.port: int | None = None
        self.url: str | None = None

    def _open(self, info: RunInfo) -> Work:
        work = _Serve(info, self.stats, self.host, self.requested_port, self.visual_hz, self.status_hz)
        self.port = work.server.port
        self.url = f"ws://{self.host}:{self.port}"
        # Printed, not logged: the operator needs the address whatever the log level.
        print(f"live view on {self.url} (Foxglove: Open connection, Foxglove WebSocket)", file=sys.stderr)
        return work


class _Serve(Work):
    """The server side: channels on a context of their own, served by the SDK's server."""

    idle_s = 0.5
    batch_s = 0.1  # a viewer sees the ticks at most 0.1 s late, at a fraction of the CPU of one by one

    def __init__(self, info: RunInfo, stats: WorkerStats, host: str, port: int, visual_hz: float,
                 status_hz: float):
        self.stats = stats
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=f"fleetctl {info.fleet.name}", host=host, port=port,
                                            context=self.context, capabilities=[Capability.Time])
        self.channels = FleetChannels(self.context, info, visual_hz=visual_hz, status_hz=status_hz,
                                      only_subscribed=True)
        self.channels.who = "live view"

    def ticks(self, batch: TickBatch, visual: Any, status: Sequence[bool | None]) -> None:
        self.channels.ticks(batch, visual, status)
        if np.any(visual):
            self.server.broadcast_time(max(0, int(batch.ints[-1, 1])))  # the viewer's clock follows the loop's
        self.stats.written = self.channels.written

    def event(self, event: Event, tick: int) -> None:
        self.channels.event(event, tick)

    def finish(self, reason: str, cpu_s: float) -> None:
        self.server.stop()
