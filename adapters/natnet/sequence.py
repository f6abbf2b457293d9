"""Frame-number bookkeeping: count drops and reorders, never go back in time
(natnet.md §6 pitfall 4).

UDP may lose, duplicate or reorder frames, and Motive's playback loops a take, so
its frame numbers go back by the take's length (any length) at every loop. The
frame number alone cannot tell the two apart; when it goes back, the datagram's
own send time does:

- a reordered datagram was *sent* before the last delivered one: its transmit
  stamp (server clock, 3.0+) is older, or its capture time is;
- a loop restart (or a Motive restart) is a *new* datagram: its transmit stamp is
  newer, although its frame number and Motive timestamp start again.

So :meth:`FrameSequence.accept` takes an ``order_ns``, the datagram's time on a
clock that only moves forward on the server: the transmit stamp in ns (3.0+), or
for 2.x the capture time mapped to the host (the clock sync resets when a loop
makes the timestamp jump back, so a looped frame maps to "now"). A frame is
delivered when its order is newer than the last delivered one's, whatever its
number; a frame number that goes back is then a restart. A server clock that jumps
back by more than ``max_late_ns`` (the Motive PC rebooted) is a restart too: no
datagram is reordered by that much.

Without an order (NatNet 2.5 has no timestamp), a number far *behind* the last
(more than ``restart_gap`` frames) with a newer capture time is a restart; anything
else not newer is discarded and counted.
"""

from __future__ import annotations


class FrameSequence:
    """Tracks the last delivered frame number, capture time and send order.

    dropped: frame numbers skipped between delivered frames (a frame that arrives
        later anyway is also counted as reordered).
    reordered: frames sent before the last delivered one, discarded.
    duplicates: frames with the last delivered number (and no newer order), discarded.
    restarts: frame numbers went back in a newer datagram (a take looped, Motive restarted).
    """

    def __init__(self, restart_gap: int = 1000, max_late_ns: int = 2_000_000_000) -> None:
        self.restart_gap = restart_gap
        self.max_late_ns = max_late_ns
        self.last_number: int | None = None
        self.last_capture_ns: int | None = None
        self.last_order_ns: int | None = None
        self.dropped = 0
        self.reordered = 0
        self.duplicates = 0
        self.restarts = 0

    def accept(self, number: int, capture_ns: int, order_ns: int | None = None) -> bool:
        """Whether a frame should be delivered; updates the counters.

        :param order_ns: when the datagram was sent, on a server-side clock that
            only moves forward (ns); None if the frame carries no such time.
        """
        last = self.last_number
        if last is None:
            return self._take(number, capture_ns, order_ns)
        last_order = self.last_order_ns
        if order_ns is not None and last_order is not None:
            return self._by_order(number, capture_ns, order_ns, last, last_order)
        if number > last:
            self.dropped += number - last - 1
            return self._take(number, capture_ns, order_ns)
        if number == last:
            self.duplicates += 1
            return False
        if last - number > self.restart_gap and capture_ns > (self.last_capture_ns or 0):
            self.restarts += 1
            return self._take(number, capture_ns, order_ns)
        self.reordered += 1
        return False

    def _by_order(self, number: int, capture_ns: int, order_ns: int, last: int,
                  last_order: int) -> bool:
        newer = order_ns > last_order or last_order - order_ns > self.max_late_ns
        if number > last and (newer or order_ns == last_order):
            self.dropped += number - last - 1
            return self._take(number, capture_ns, order_ns)
        if number < last and newer:
            self.restarts += 1
            return self._take(number, capture_ns, order_ns)
        if number == last:
            self.duplicates += 1
            return False
        self.reordered += 1  # sent before the last delivered frame (maybe a loop earlier)
        return False

    def _take(self, number: int, capture_ns: int, order_ns: int | None) -> bool:
        self.last_number = number
        self.last_capture_ns = capture_ns
        self.last_order_ns = order_ns
        return True
