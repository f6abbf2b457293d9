"""A sink that does its work on a thread of its own, behind a bounded queue.

The loop only puts the tick's record on the queue (O(1), no encoding). A full queue drops
the record and counts it, so a real-time loop never waits; events are never dropped. A
loop on a simulated clock running ahead of the wall clock waits for room instead (no
robot is delayed by it, and the record is kept): ``when_full``.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import structlog

from fleetctl.reasons import Ending
from fleetctl.records import Event, RunInfo, TickRecord
from fleetctl.sinks.base import Sink
from fleetctl.sinks.packed import TickBatch, frame_shape

log = structlog.get_logger(__name__)

#: Records queued behind the worker beyond which a real-time run's worker skips the
#: Foxglove view to catch up (the fleetctl channels are always complete).
SHED_BACKLOG = 50


@dataclass
class WorkerStats:
    """What the worker did: messages written, records dropped, its thread's CPU time (s)."""

    written: int = 0
    dropped: int = 0
    writer_cpu_s: float = 0.0
    finished: bool = False


def runs_ahead(origin: tuple[int, int] | None, now_ns: int) -> bool:
    """Whether the loop's clock has run well ahead of the wall clock since ``origin``
    (clock ns, wall ns): a simulated clock, where waiting delays no robot."""
    if origin is None:
        return False
    clock_s = (now_ns - origin[0]) * 1e-9
    wall_s = (time.monotonic_ns() - origin[1]) * 1e-9
    return clock_s > 2.0 * wall_s + 1.0


class Work:
    """The worker side of a :class:`QueuedSink`: called only from its thread."""

    #: Wall-clock s between two calls of ``idle`` (also the queue's poll timeout).
    idle_s = 0.25
    #: Behind a real-time loop, wall-clock s to let records gather before working through
    #: them: a thread woken for every tick pays a cold start each time (on the machines
    #: measured, 2–3× a tick's own work); a batch pays it once. 0: work at every record.
    batch_s = 0.0

    def ticks(self, batch: TickBatch, visual: Any, status: Sequence[bool | None]) -> None:
        """A run of ticks handed over together: ``visual`` one flag or one per tick (False:
        skip the Foxglove view, to catch up), ``status`` whether each tick's link statuses
        are due (None: the work decides)."""

    def event(self, event: Event, tick: int) -> None: ...

    def idle(self) -> None:
        """Every ``idle_s`` of wall time (a recorder closes its chunk here)."""

    def finish(self, reason: str, cpu_s: float) -> None: ...


class HandOverSink(Sink):
    """A sink that hands each tick over to work done elsewhere (a thread, a process).

    :param queue_size: records the loop may hand over before the worker catches up.
    :param when_full: ``drop`` the record (and count it), ``wait`` for room, or ``auto``:
        drop while the loop's clock keeps pace with the wall clock, wait when it runs well
        ahead of it (a simulated dry run).
    """

    #: The loop need not compute all-pairs distances for this sink: its worker does, when it needs them.
    needs_distances = False

    def __init__(self, queue_size: int = 4096, when_full: str = "auto"):
        if when_full not in ("auto", "drop", "wait"):
            raise ValueError(f"when_full must be auto, drop or wait, not {when_full!r}")
        self.queue_size, self.when_full = queue_size, when_full
        self.stats = WorkerStats()
        self._origin: tuple[int, int] | None = None  # (clock ns, wall ns) of the first tick

    @property
    def dropped(self) -> int:
        return self.stats.dropped

    @property
    def written(self) -> int:
        return self.stats.written

    def _note_origin(self, now_ns: int) -> None:
        if self._origin is None:
            self._origin = (now_ns, time.monotonic_ns())

    def _may_wait(self, now_ns: int) -> bool:
        """Whether a full queue waits for room (``when_full``) rather than drop."""
        if self.when_full != "auto":
            return self.when_full == "wait"
        return runs_ahead(self._origin, now_ns)


class QueuedSink(HandOverSink):
    """Base of the recorder's thread form and the live view: ``_open`` returns the
    :class:`Work`, done on a thread of this process (see :class:`HandOverSink`)."""

    thread_name = "fleetctl-worker"

    def __init__(self, queue_size: int = 4096, when_full: str = "auto"):
        super().__init__(queue_size, when_full)
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._overflow: deque = deque()  # events are never dropped: they wait here
        self._thread: threading.Thread | None = None
        self._ticks = 0  # ticks handed over so far, to stamp events with their tick
        self._period_ns = 0

    def _open(self, info: RunInfo) -> Work:
        raise NotImplementedError

    # -------------------------------------------------------------- loop side

    def on_start(self, info: RunInfo) -> None:
        self._period_ns = round(info.period_s * 1e9)
        work = self._open(info)  # fails here, before any robot moves, if it cannot start
        self._thread = threading.Thread(target=self._drain, args=(work,), name=self.thread_name, daemon=True)
        self._thread.start()

    def on_tick(self, record: TickRecord) -> None:
        """Hand the record over: O(1); a full queue drops it (see ``when_full``)."""
        item = ("tick", record, self._ticks)
        self._ticks += 1
        self._note_origin(record.now_ns)
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            if not (self._may_wait(record.now_ns) and self._wait_put(item)):
                self.stats.dropped += 1

    def _wait_put(self, item: tuple, timeout_s: float = 10.0) -> bool:
        try:
            self._queue.put(item, timeout=timeout_s)
            return True
        except queue.Full:  # the worker is stuck: drop rather than hang the run
            return False

    def on_event(self, event: Event) -> None:
        if self._thread is not None:
            self._put_event(event)

    def on_stop(self, ending: Ending) -> None:
        """Finish after the last record; waits up to 10 s for the worker."""
        if self._thread is None:
            return
        try:
            self._queue.put(("stop", str(ending), self._ticks), timeout=5.0)
        except queue.Full:
            log.error("worker queue stuck; closing without the last records", sink=self.thread_name)
        self._thread.join(timeout=10.0)
        if self._thread.is_alive():
            log.error("worker did not finish in 10 s", sink=self.thread_name)
        self._thread = None

    def _put_event(self, event: Event) -> None:
        try:
            self._queue.put_nowait(("event", event, self._ticks))
        except queue.Full:
            self._overflow.append(("event", event, self._ticks))  # deque.append never blocks

    # -------------------------------------------------------------- worker side

    def _yield_to_loop(self, rec: TickRecord, work_ns: int) -> None:
        """On the wall clock, start no work that would still hold the interpreter when the
        loop wakes for its next tick: wait until that tick is done instead. The loop then
        never waits for this thread at its deadline (its lateness stays its own)."""
        now = time.monotonic_ns()
        if abs(now - rec.now_ns) > 10**9:  # not the host's monotonic clock: nothing to align with
            return
        period, guard = self._period_ns, 200_000
        next_ns = rec.t_ns + period
        if period <= 0:
            return
        while next_ns <= now:  # behind the loop: align with its coming deadline
            next_ns += period
        if now + work_ns + guard > next_ns:
            busy = max(int(rec.compute_s * 1e9), 0) + guard  # the loop's own tick, after its deadline
            time.sleep(min(period, next_ns + busy - now) * 1e-9)

    def _drain(self, work: Work) -> None:
        """Work through the queue until the stop item; always finishes. The ticks queued
        together go to the work as one :class:`TickBatch`."""
        cpu0, reason = time.thread_time(), "worker failed"
        last_idle = time.monotonic()
        origin: tuple[int, int] | None = None
        tick_ns = idle_ns = 0  # how long the work of a batch, and of an idle call, takes (wall ns)
        last: TickRecord | None = None
        items = self._queue
        # a batch gathers at most half the backlog that sheds the view
        batch_s = min(work.batch_s, SHED_BACKLOG // 2 * self._period_ns * 1e-9)
        wall_clock = False  # the loop runs on this host's monotonic clock (a real-time run)
        item: tuple | None = None
        try:
            while True:
                if item is None:
                    try:
                        item = items.get(timeout=work.idle_s)
                    except queue.Empty:
                        pass
                while self._overflow:
                    work.event(*self._overflow.popleft()[1:])
                kind, payload, tick = item or (None, None, None)
                item = None
                if kind == "stop":
                    reason = payload
                    break
                if kind == "tick":
                    if origin is None:
                        origin = (payload.now_ns, time.monotonic_ns())
                        wall_clock = abs(origin[1] - origin[0]) < 10**9
                    ahead = runs_ahead(origin, payload.now_ns)
                    if not ahead:
                        self._yield_to_loop(payload, tick_ns)
                    run, item = self._run_of(payload)
                    # Behind a real-time loop: skip the view of a tick with many records behind it.
                    behind = items.qsize() + np.arange(len(run) - 1, -1, -1)
                    visual = ahead | (behind < SHED_BACKLOG)
                    t = time.monotonic_ns()
                    work.ticks(TickBatch.of(run, self.stats.dropped), visual, [None] * len(run))
                    tick_ns = max(int(0.9 * tick_ns + 0.1 * (time.monotonic_ns() - t)), time.monotonic_ns() - t)
                    last = run[-1]
                    if batch_s and wall_clock and item is None and items.empty():
                        time.sleep(batch_s)  # the batch is done: let the next one gather
                elif kind == "event":
                    work.event(payload, tick)
                if time.monotonic() - last_idle >= work.idle_s:
                    if last is not None and not runs_ahead(origin, last.now_ns):
                        self._yield_to_loop(last, idle_ns)
                    t = time.monotonic_ns()
                    work.idle()
                    idle_ns = time.monotonic_ns() - t
                    last_idle = time.monotonic()
        except Exception:
            log.exception("sink failed", sink=self.thread_name)
        finally:
            self.stats.writer_cpu_s = time.thread_time() - cpu0
            try:
                work.finish(reason, self.stats.writer_cpu_s)
            finally:
                self.stats.writer_cpu_s = time.thread_time() - cpu0  # closing the file included
                self.stats.finished = True

    def _run_of(self, first: TickRecord, most: int = 50) -> tuple[list[TickRecord], tuple | None]:
        """The ticks queued behind ``first`` with its frame's shape (at most ``most``), and
        the item that ended the run (None: the queue was empty)."""
        run, key = [first], frame_shape(first.frame)
        while len(run) < most:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return run, None
            if item[0] != "tick" or frame_shape(item[1].frame) != key:
                return run, item
            run.append(item[1])
        return run, None


