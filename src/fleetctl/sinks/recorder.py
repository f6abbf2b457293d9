"""Recording of a run to MCAP and its live view in Foxglove, from one writer process.

    Recorder("logs/run.mcap")                                  # the file
    Recorder("logs/run.mcap", live=("127.0.0.1", 8765))        # the file and the live view
    Recorder(None, live=parse_address("0.0.0.0:8765"))         # the live view only

The loop's side (this module) only packs each tick (:func:`~fleetctl.sinks.packed.pack`: a
few µs, no system call) onto a bounded queue; a sender thread writes everything queued to
the writer process (:mod:`fleetctl.sinks.writer`) every ``batch_s`` (0.25 s) in one pipe
write, whose system call releases the interpreter lock. Measured in a 100 Hz run, a batch
every 0.25 s costs the writer half the CPU of one every 50 ms, each wake paying a cold
start. A writer thread in the loop's process would share its interpreter: on a 2-core
machine a second busy Python thread doubles the CPU the same encoding costs, and the loop,
woken at its deadline, waits for the lock.

A full queue drops the tick and counts it (events are never dropped), unless the run is
not real time: a simulated clock waits for room instead (no robot is delayed, the record
is kept). The writer runs in a session of its own: a Ctrl-C at the terminal reaches only
the run's process, whose stop ends the writer after the last tick.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import threading
from collections import deque
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np
import structlog

from fleetctl.errors import FleetError
from fleetctl.reasons import Ending, EventKind
from fleetctl.records import Event, RunInfo, TickRecord
from fleetctl.sinks.base import Sink
from fleetctl.sinks.schemas import dumps
from fleetctl.sinks.packed import LENGTH, Decimation, pack, pack_status

log = structlog.get_logger(__name__)


class Recorder(Sink):
    """Loop sink recording the run to an MCAP file and, with ``live``, serving it to
    Foxglove, both from one writer process (see the module docstring).

    :param path: the MCAP file (its folder is created; an existing file is replaced); None: none.
    :param live: (host, port) of the live view's WebSocket server (port 0: any free one,
        :attr:`port` tells which once started); None: no live view.
    :param queue_size: ticks the loop may hand over before the writer catches up.
    :param when_full: ``drop`` the tick (and count it), ``wait`` for room, or ``auto``:
        drop in a real-time run, wait on a simulated clock.
    :param chunk_size: bytes of messages per chunk at most (before compression).
    :param flush_s: wall-clock s between chunk closes and file flushes (bounds crash loss).
    :param visual_hz: rate of the Foxglove scene, transform, front-point and metrics channels, Hz.
    :param status_hz: rate of link and pose-source status, Hz.
    :param compression: ``zstd`` (level 1), ``lz4`` or ``none`` (Foxglove reads all three).
    """

    name = "fleetctl-recorder"
    needs_distances = False  # the writer computes the distances it draws
    batch_s = 0.25  # at most this much is lost with the run's process and its writer both killed
    start_timeout_s = 60.0

    def __init__(self, path: str | Path | None = None, *, live: tuple[str, int] | None = None,
                 queue_size: int = 4096, when_full: str = "auto", chunk_size: int = 512 * 1024,
                 flush_s: float = 0.25, visual_hz: float = 20.0, status_hz: float = 10.0,
                 compression: str = "zstd"):
        if when_full not in ("auto", "drop", "wait"):
            raise ValueError(f"when_full must be auto, drop or wait, not {when_full!r}")
        if compression not in ("none", "lz4", "zstd"):
            raise ValueError(f"compression must be none, lz4 or zstd, not {compression!r}")
        self.path = None if path is None else Path(path)
        self.live, self.queue_size, self.when_full, self.status_hz = live, queue_size, when_full, status_hz
        self.options = dict(chunk_size=chunk_size, flush_s=flush_s, visual_hz=visual_hz, compression=compression)
        self.port: int | None = None
        self.dropped = self.written = 0
        self.writer_cpu_s = 0.0
        self.writer_modules: list[str] = []  # the fleetctl modules the writer process imported
        self.finished = False
        self._items: deque[bytes | tuple] = deque()  # a tuple: a tick and its statuses, for the sender
        self._room = threading.Condition()
        self._stopping = threading.Event()
        self._sender: threading.Thread | None = None
        self._ticks = 0
        self._flags: tuple | None = None  # what the gate read at the last tick

    def on_start(self, info: RunInfo) -> None:
        """Start the writer process and wait until its file and server are open (it fails
        here, before any robot moves), then record the start."""
        self._status = Decimation(self.status_hz, info.period_s)
        self._wait = self.when_full == "wait" or (self.when_full == "auto" and not info.realtime)
        port = self._spawn((self.path, self.live, info, self.options))
        if self.live is not None:
            self.port = port
            # Printed, not logged: the operator needs the address whatever the log level.
            print(f"live view on ws://{self.live[0]}:{port} (Foxglove: Open connection, Foxglove WebSocket)",
                  file=sys.stderr)
        self._sender = threading.Thread(target=self._send, name=f"{self.name}-sender", daemon=True)
        self._sender.start()
        mode = "dry run" if info.dry_run else "lab run"
        self.on_event(Event(0.0, EventKind.START, data={"by": "recorder"}, reason=(
            f"{mode} of {info.fleet.name}: {len(info.ids)} robots at {1.0 / info.period_s:g} Hz, "
            f"poses {info.pose_source}, links {info.robot_link}")))

    def _spawn(self, arguments: tuple) -> int | None:
        """The writer process: a fresh interpreter running :mod:`fleetctl.sinks.child` (nothing
        of the caller's script is imported again), in a session of its own. Its port."""
        to_child, from_child = os.pipe(), os.pipe()
        command = [sys.executable, "-m", "fleetctl.sinks.child", str(to_child[0]), str(from_child[1])]
        self._process = subprocess.Popen(command, pass_fds=(to_child[0], from_child[1]), start_new_session=True)
        os.close(to_child[0])
        os.close(from_child[1])
        self._conn, self._replies = Connection(to_child[1], readable=False), Connection(from_child[0], writable=False)
        try:
            self._conn.send(arguments)
            answer = self._replies.recv() if self._replies.poll(self.start_timeout_s) else ("failed", "no answer")
        except (EOFError, OSError):
            answer = ("failed", f"its process ended at start (exit {self._process.poll()})")
        if answer[0] != "ready":
            self._close()
            raise FleetError(f"{self.name}: {answer[1]}")
        return answer[1]

    def on_tick(self, record: TickRecord) -> None:
        """Pack the tick and queue it: no system call; a full queue drops it (see ``when_full``)."""
        if self._sender is None:
            return
        self._ticks += 1
        if not self._sender.is_alive() or (len(self._items) >= self.queue_size and not self._wait_for_room()):
            self.dropped += 1  # the writer is gone or behind: count, never block a real-time loop
            return
        tick = pack(record, self.dropped)
        due = self._status_due(record)
        self._items.append((tick, record.link_status, dict(record.source_status)) if due else tick)

    def _status_due(self, rec: TickRecord) -> bool:
        """Whether a tick's link statuses go along: at ``status_hz`` of its clock time, and
        at once when a field the safety gate reads changes, so a replay can rebuild every
        tick's gate input from the decimated ``/fleet/status``."""
        a = rec.link_arrays  # what the gate read, as arrays when the loop gave them
        if a is None:
            flags = tuple((s.connected, s.lost, s.battery_v, s.stalled, s.motors_enabled)
                          for s in rec.link_status.values())
        else:
            flags = tuple(np.ascontiguousarray(x).tobytes() for x in (a.connected, a.lost, a.battery_v, a.stalled,
                                                                      a.motors))
        changed, self._flags = flags != self._flags, flags
        return changed or self._status.take(rec.t_ns)

    def _wait_for_room(self, timeout_s: float = 10.0) -> bool:
        with self._room:
            return self._wait and self._room.wait_for(lambda: len(self._items) < self.queue_size, timeout_s)

    def on_event(self, event: Event) -> None:
        if self._sender is None or not self._sender.is_alive():
            return
        message = dumps({**event.to_dict(), "tick": self._ticks, "data": dict(event.data)})
        robots = f" [{', '.join(event.robots)}]" if event.robots else ""
        text = f"{event.kind}: {event.reason}{robots}"
        self._items.append(pickle.dumps(("event", event.t, message, event.level, text)))

    def on_stop(self, ending: Ending) -> None:
        """Send what is queued and the stop; wait up to 10 s for the writer to finish."""
        if self._sender is None:
            return
        self._items.append(pickle.dumps(("stop", str(ending), self.dropped)))
        self._stopping.set()
        self._sender.join(10.0)
        try:
            if self._replies.poll(10.0):
                report = self._replies.recv()
                self.written, self.writer_cpu_s = report["written"], report["cpu_s"]
                self.writer_modules, self.finished = report["modules"], True
        except (EOFError, OSError):
            pass
        if not self.finished:
            log.error("writer ended without its report", sink=self.name, exit=self._process.poll())
        self._close()
        self._sender = None

    def _send(self) -> None:
        """Every ``batch_s``, everything queued in one write (the pipe's back-pressure is
        this thread's alone: the loop never waits on it)."""
        items = self._items
        while True:
            stopping = self._stopping.wait(self.batch_s)
            batch = [items.popleft() for _ in range(len(items))]
            with self._room:
                self._room.notify_all()
            if batch:
                try:
                    self._conn.send_bytes(b"".join(LENGTH.pack(len(x)) + x for x in _items(batch)))
                except OSError as exc:  # the writer is gone: nothing more can be written
                    log.error("writer process lost", sink=self.name, error=str(exc))
                    return
            if stopping and not items:
                return

    def _close(self) -> None:
        self._conn.close()
        try:
            self._process.wait(10.0)
        except subprocess.TimeoutExpired:
            log.error("writer did not finish in 10 s", sink=self.name)
            self._process.kill()
        self._replies.close()


def _items(batch: list):
    """The pipe's items of a batch: a tick queued with its statuses becomes two."""
    for item in batch:
        yield from [item] if isinstance(item, bytes) else [item[0], pack_status(item[1], item[2])]
