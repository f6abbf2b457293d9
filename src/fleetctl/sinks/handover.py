"""A sink whose work runs in a child process: the loop only packs a tick's numbers.

A writer thread in the loop's process shares its interpreter lock: measured on a 2-core
machine, a second busy Python thread doubles the CPU that the same encoding costs, and the
loop, woken at its deadline, waits for the lock. In a process of its own the work has an
interpreter, a core and warm caches to itself. What crosses:

- the loop (:meth:`ChildSink.on_tick`): a tick's arrays packed into one buffer of doubles
  and one of flags, with its integers, frame and, when due, the link statuses (pickled),
  appended to a bounded queue: a few µs, no system call;
- a sender thread: every ``batch_s`` (0.25 s), everything queued, in one pipe write (its
  system call releases the interpreter lock). The child then works through a batch with
  warm caches: measured in a 100 Hz run, a batch every 0.25 s costs the child half the
  CPU of one every 50 ms (220 against 420 µs a tick), each wake paying a cold start;
- the child: stacks each run of ticks into a :class:`~fleetctl.sinks.packed.TickBatch`
  (no tick is unpacked unless its work needs a record) and hands it to the
  :class:`~fleetctl.sinks.worker.Work`, then reports its CPU time and counts at the end.

A full queue drops the tick and counts it (events are never dropped); a simulated clock
running ahead waits for room instead, as :class:`~fleetctl.sinks.worker.QueuedSink`. If the
loop's process dies, the child reads to the end of the pipe and finishes its work (a
recording is closed properly). The child runs in a session of its own: a Ctrl-C at the
terminal reaches only the loop's process, whose stop ends the child after the last tick.
"""

from __future__ import annotations

import importlib
import os
import pickle
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from multiprocessing.connection import Connection
from typing import Any

import structlog

from fleetctl.errors import FleetError
from fleetctl.reasons import Ending
from fleetctl.records import Event, RunInfo, TickRecord
from fleetctl.sinks.packed import TickBatch, pack, shape_key
from fleetctl.sinks.worker import HandOverSink, Work

log = structlog.get_logger(__name__)

_LEN = struct.Struct("<I")


# ------------------------------------------------------------------ the loop's side


class ChildSink(HandOverSink):
    """Base of a sink working in a child process: ``_work_args`` names the module-level
    function that opens its :class:`Work` there; ``_status_due`` says when a tick's link
    statuses go along (queue and drops: :class:`~fleetctl.sinks.worker.HandOverSink`)."""

    thread_name = "fleetctl-child"
    batch_s = 0.25  # at most this much is lost with the run's process and its writer both killed
    start_timeout_s = 60.0

    def __init__(self, queue_size: int = 4096, when_full: str = "auto"):
        super().__init__(queue_size, when_full)
        self._items: deque[bytes] = deque()
        self._ticks = 0
        self._process: Any = None
        self._sender: threading.Thread | None = None
        self._stopping = threading.Event()

    def _work_args(self, info: RunInfo) -> tuple:
        """(module-level function, its arguments): called in the child, returns the Work."""
        raise NotImplementedError

    def _status_due(self, rec: TickRecord) -> bool:
        return False

    def on_start(self, info: RunInfo) -> None:
        """Start the child and wait until its work is open (it fails here, before any robot
        moves). The child is a fresh interpreter running :mod:`fleetctl.sinks.child` (nothing
        of the caller's script is imported again), in a session of its own: the loop's
        process decides when it stops, and a Ctrl-C at the terminal reaches only that."""
        to_child, from_child = os.pipe(), os.pipe()
        command = [sys.executable, "-m", "fleetctl.sinks.child", str(to_child[0]), str(from_child[1])]
        self._process = subprocess.Popen(command, pass_fds=(to_child[0], from_child[1]), start_new_session=True)
        os.close(to_child[0])
        os.close(from_child[1])
        self._conn, self._replies = Connection(to_child[1], readable=False), Connection(from_child[0], writable=False)
        try:
            self._conn.send(self._work_args(info))
            answer = self._replies.recv() if self._replies.poll(self.start_timeout_s) else ("failed", "no answer")
        except (EOFError, OSError):
            answer = ("failed", f"its process ended at start (exit {self._process.poll()})")
        if answer[0] != "ready":
            self._close()
            raise FleetError(f"{self.thread_name}: {answer[1]}")
        self._sender = threading.Thread(target=self._send, name=f"{self.thread_name}-sender", daemon=True)
        self._sender.start()

    def _close(self) -> None:
        self._conn.close()
        try:
            self._process.wait(10.0)
        except subprocess.TimeoutExpired:
            log.error("child did not finish in 10 s", sink=self.thread_name)
            self._process.kill()
        self._replies.close()

    def on_tick(self, record: TickRecord) -> None:
        """Pack the tick and queue it: no system call; a full queue drops it (see ``when_full``)."""
        if self._sender is None:
            return
        self._ticks += 1
        if not self._sender.is_alive():  # the child is gone: count, never wait
            self.stats.dropped += 1
            return
        self._note_origin(record.now_ns)
        if len(self._items) >= self.queue_size and not self._wait_for_room(record.now_ns):
            self.stats.dropped += 1
            return
        self._items.append(pack(record, self._status_due(record), self.stats.dropped))

    def _wait_for_room(self, now_ns: int, timeout_s: float = 10.0) -> bool:
        ahead = self._may_wait(now_ns)
        deadline = time.monotonic() + timeout_s
        while ahead and len(self._items) >= self.queue_size and time.monotonic() < deadline:
            time.sleep(0.001)
        return len(self._items) < self.queue_size

    def on_event(self, event: Event) -> None:
        if self._sender is not None and self._sender.is_alive():
            self._items.append(pickle.dumps(("event", event, self._ticks), protocol=pickle.HIGHEST_PROTOCOL))

    def on_stop(self, ending: Ending) -> None:
        """Send what is queued and the stop; wait up to 10 s for the child to finish."""
        if self._sender is None:
            return
        self._items.append(pickle.dumps(("stop", str(ending), self.stats.dropped)))
        self._stopping.set()
        self._sender.join(10.0)
        try:
            if self._replies.poll(10.0):
                report = self._replies.recv()
                self.stats.written, self.stats.writer_cpu_s = report["written"], report["cpu_s"]
                self.stats.finished = True
        except (EOFError, OSError):
            pass
        if not self.stats.finished:
            log.error("child ended without its report", sink=self.thread_name, exit=self._process.poll())
        self._close()
        self._sender = None

    def _send(self) -> None:
        """Every ``batch_s``, everything queued in one write (the pipe's back-pressure is
        this thread's alone: the loop never waits on it)."""
        items = self._items
        while True:
            stopping = self._stopping.wait(self.batch_s)
            batch = [items.popleft() for _ in range(len(items))]
            if batch:
                try:
                    self._conn.send_bytes(b"".join(_LEN.pack(len(x)) + x for x in batch))
                except OSError as exc:  # the child is gone: nothing more can be written
                    log.error("child process lost", sink=self.thread_name, error=str(exc))
                    return
            if stopping and not items:
                return


# ------------------------------------------------------------------ the child's side


def serve(conn: Connection, replies: Connection) -> None:
    """The child (started by :mod:`fleetctl.sinks.child`, at a lower priority): open the
    work, then apply every item the loop sends until the stop or the end of the pipe (the
    loop's process died); always finishes the work."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the loop's process decides when to stop
    try:
        make, *args = conn.recv()
        child = _Child(*make(*args))
        # What a tick's link statuses unpickle into (the loop's status view, the adapters'
        # status functions) needs the session package: imported now, before any robot
        # moves, rather than as a second of CPU at the run's first status.
        importlib.import_module("fleetctl.session")
    except Exception as exc:  # noqa: BLE001 - reported to the loop's side, which raises it
        replies.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    replies.send(("ready",))
    work, cpu0, stop, last_idle = child.work, time.process_time(), None, time.monotonic()
    try:
        while stop is None:
            if conn.poll(work.idle_s):
                try:
                    stop = child.apply(conn.recv_bytes())
                except EOFError:
                    break
            if time.monotonic() - last_idle >= work.idle_s:
                work.idle()
                last_idle = time.monotonic()
    except Exception:  # noqa: BLE001 - logged; the work is still finished below
        log.exception("child sink failed")
    finally:
        work.finish(stop or "the run's process ended without a stop", time.process_time() - cpu0)
        try:
            replies.send({"written": work.stats.written, "cpu_s": time.process_time() - cpu0})
        except OSError:
            pass


#: A real-time run's ticks older than this (wall s) are written without the Foxglove view:
#: the child is behind and catches up.
BEHIND_S = 0.5
#: Ticks encoded together at most (their arrays stay in the caches).
RUN_MAX = 50


class _Child:
    """The items of the pipe, applied to the work (which keeps its ``stats``)."""

    def __init__(self, work: Work, n: int):
        self.work, self.n = work, n
        self.wall_clock: bool | None = None  # the loop runs on this host's monotonic clock

    def apply(self, data: bytes) -> str | None:
        """Hand a batch's items to the work, runs of ticks of one shape as a
        :class:`TickBatch`; the stop's reason, if the batch holds it."""
        at, view, run = 0, memoryview(data), []
        try:
            while at < len(data):
                (size,) = _LEN.unpack_from(data, at)
                item = pickle.loads(view[at + 4:at + 4 + size])
                at += 4 + size
                if item[0] == "tick":
                    if run and (len(run) >= RUN_MAX or shape_key(item[1:]) != shape_key(run[-1])):
                        self._ticks(run)
                    run.append(item[1:])
                    continue
                self._ticks(run)
                if item[0] == "event":
                    self.work.event(item[1], item[2])
                else:  # the stop, with the drops counted after the last tick handed over
                    self.work.stats.dropped = item[2]
                    return item[1]
        finally:
            self._ticks(run)
        return None

    def _ticks(self, run: list) -> None:
        if not run:
            return
        batch = TickBatch(self.n, run)
        run.clear()
        late_s = (time.monotonic_ns() - batch.ints[:, 2]) * 1e-9
        if self.wall_clock is None:
            self.wall_clock = bool(abs(late_s[0]) < 1.0)
        self.work.stats.dropped = int(batch.ints[-1, 3])
        visual = ~(late_s > BEHIND_S) if self.wall_clock else True
        self.work.ticks(batch, visual, [s is not None for s in batch.statuses])

