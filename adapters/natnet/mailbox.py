"""The newest pose frame, handed from the receive thread to the loop, which may wait for it.

The receive thread ``put``s each new frame; the loop ``take``s the newest (older ones it
never took are coalesced) or ``wait``s until one newer than its last arrives. The frame
and its count change together under one lock, so a frame that arrives while the loop
takes another is neither lost to the wait nor taken twice.
"""

from __future__ import annotations

import threading

from fleetctl import PoseFrame


class FrameMailbox:
    """One slot: the newest frame, and whether the loop has taken it yet."""

    def __init__(self, empty: PoseFrame) -> None:
        self._ready = threading.Condition(threading.Lock())
        self._frame = empty
        self._put = 0  # frames put so far
        self._taken = 0  # the count of the frame the loop took last
        self._woken = False

    def put(self, frame: PoseFrame) -> None:
        with self._ready:
            self._frame = frame
            self._put += 1
            self._ready.notify_all()

    def take(self) -> PoseFrame:
        with self._ready:
            self._taken = self._put
            return self._frame

    def wait(self, timeout_s: float) -> bool:
        """True once a frame newer than the last taken is here (at once if it already is);
        False after ``timeout_s`` without one, or when woken."""
        with self._ready:
            arrived = self._ready.wait_for(lambda: self._put > self._taken or self._woken, max(timeout_s, 0.0))
            return bool(arrived) and self._put > self._taken

    def wake(self) -> None:
        """End the pending wait and every later one (the run is stopping)."""
        with self._ready:
            self._woken = True
            self._ready.notify_all()
