"""Frame-number bookkeeping: count drops and reorders, never go back in time
(natnet.md §6 pitfall 4).

UDP may lose, duplicate or reorder frames. A frame is delivered only if its
number is newer than the last delivered one. A number far *behind* the last one
(more than ``restart_gap`` frames) whose capture time is still newer is a new
session (Motive restarted, or a playback loop) and is accepted as a restart;
anything else not newer is discarded and counted.
"""

from __future__ import annotations


class FrameSequence:
    """Tracks the last delivered frame number and capture time.

    dropped: frame numbers skipped between delivered frames (a frame that arrives
        later anyway is also counted as reordered).
    reordered: frames older than the last delivered one, discarded.
    duplicates: frames with the last delivered number, discarded.
    restarts: sessions restarted (frame numbers jumped far back).
    """

    def __init__(self, restart_gap: int = 1000) -> None:
        self.restart_gap = restart_gap
        self.last_number: int | None = None
        self.last_capture_ns: int | None = None
        self.dropped = 0
        self.reordered = 0
        self.duplicates = 0
        self.restarts = 0

    def accept(self, number: int, capture_ns: int) -> bool:
        """Whether a frame should be delivered; updates the counters."""
        last = self.last_number
        if last is None or number > last:
            if last is not None:
                self.dropped += number - last - 1
            return self._take(number, capture_ns)
        if number == last:
            self.duplicates += 1
            return False
        if last - number > self.restart_gap and capture_ns > (self.last_capture_ns or 0):
            self.restarts += 1
            return self._take(number, capture_ns)
        self.reordered += 1
        return False

    def _take(self, number: int, capture_ns: int) -> bool:
        self.last_number = number
        self.last_capture_ns = capture_ns
        return True
