"""Server clock -> host monotonic clock, without extra traffic (natnet.md §5).

Each frame gives one sample ``receive_ns - transmit_ns`` (host receive time minus
the server's transmit time, both in ns). Its true value is the clock offset plus
that frame's network and scheduling delay, so the least-delayed sample in a
sliding window bounds the offset best (it still contains the minimum delay,
under 1 ms on a wired LAN). The window lets the estimate follow clock drift.

A sample far above the current minimum (a server restart, a clock jump) resets
the window: otherwise every capture time would lag by the jump for a whole window.
"""

from __future__ import annotations

from collections import deque


def ticks_to_ns(ticks: int, frequency_hz: int) -> int:
    """Server ticks -> ns on the server's clock (exact integer arithmetic)."""
    return ticks * 1_000_000_000 // frequency_hz


class ClockSync:
    """Sliding-window minimum of ``receive_ns - server_ns``.

    :param window_ns: how long a sample stays a candidate, host ns.
    :param reset_ns: a sample this far above the minimum restarts the estimate.
    :param max_samples: bound on the window's memory whatever the frame rate.
    """

    def __init__(self, window_ns: int = 5_000_000_000, reset_ns: int = 500_000_000,
                 max_samples: int = 4096) -> None:
        self.window_ns = window_ns
        self.reset_ns = reset_ns
        self.max_samples = max_samples
        # (receive_ns, sample), samples increasing from left to right: the left is the min.
        self._window: deque[tuple[int, int]] = deque()
        self.resets = 0

    @property
    def offset_ns(self) -> int | None:
        """Host ns minus server ns; None before the first sample."""
        return self._window[0][1] if self._window else None

    def update(self, receive_ns: int, server_ns: int) -> int:
        """Add one frame's (host receive time, server transmit time); the new offset."""
        sample = receive_ns - server_ns
        window = self._window
        if window and sample > window[0][1] + self.reset_ns:
            window.clear()
            self.resets += 1
        while window and window[-1][1] >= sample:
            window.pop()
        window.append((receive_ns, sample))
        horizon = receive_ns - self.window_ns
        while window[0][0] < horizon or len(window) > self.max_samples:
            window.popleft()
        return window[0][1]

    def to_host_ns(self, server_ns: int) -> int:
        """A server time (ns) on the host's monotonic clock; needs one update first."""
        offset = self.offset_ns
        if offset is None:
            raise RuntimeError("no clock sample yet")
        return server_ns + offset

    def reset(self) -> None:
        self._window.clear()
