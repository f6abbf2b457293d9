"""Clocks for the control loop: the wall (monotonic) clock and a simulated one.

The loop asks its clock for the time and waits for deadlines through it, so a dry
run on a SimClock takes the same code path as a real run, only faster.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now_ns(self) -> int:
        """Monotonic time in ns."""

    def sleep_until(self, deadline_ns: int) -> None:
        """Block until ``deadline_ns`` (returns at once if it is past)."""

    def interrupt(self) -> None:
        """Wake a pending ``sleep_until`` early (an operator stop)."""


class MonotonicClock:
    """The host's monotonic clock; waits block (no spinning)."""

    def __init__(self) -> None:
        self._wake = threading.Event()

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        # Event.wait blocks on a monotonic timeout; it wakes early only on interrupt().
        while (remaining := deadline_ns - time.monotonic_ns()) > 0:
            if self._wake.wait(remaining * 1e-9):
                self._wake.clear()
                return

    def interrupt(self) -> None:
        """Wake a pending sleep_until (used by an operator stop)."""
        self._wake.set()


class SimClock:
    """Simulated time: sleep_until jumps straight to the deadline."""

    def __init__(self, start_ns: int = 0) -> None:
        self._now = start_ns

    def now_ns(self) -> int:
        return self._now

    def sleep_until(self, deadline_ns: int) -> None:
        self._now = max(self._now, deadline_ns)

    def advance(self, dt_ns: int) -> None:
        self._now += dt_ns

    def interrupt(self) -> None:
        pass
