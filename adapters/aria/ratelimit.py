"""Byte budgeting for a slow serial link.

At 9600 baud the link moves about 960 bytes/s. The driver plans to use a fraction
of that and leaves room for the robot's SIPs (a radio bridge shares one channel),
and writes only when the budget allows: the newest setpoint replaces an older
unsent one, so nothing queues up behind the link.
"""

from __future__ import annotations

from collections import deque


def link_bytes_per_s(baud: int) -> float:
    """Raw byte rate of an 8N1 serial link: 10 bits per byte."""
    return baud / 10.0


def command_budget_bytes_per_s(baud: int, utilization: float, sip_bytes_per_s: float) -> float:
    """Bytes/s the driver may write: ``utilization`` of the link minus the SIP stream."""
    return max(0.0, link_bytes_per_s(baud) * utilization - sip_bytes_per_s)


class ByteBudget:
    """A token bucket in bytes: refills at ``rate`` bytes/s up to ``burst`` bytes."""

    def __init__(self, rate: float, burst: float, now: float) -> None:
        self.rate = rate
        self.burst = burst
        self._tokens = burst
        self._t = now

    def _refill(self, now: float) -> None:
        self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate)
        self._t = now

    def try_take(self, n: int, now: float) -> bool:
        """Spend ``n`` bytes if the budget holds them; False (nothing spent) otherwise."""
        self._refill(now)
        if self._tokens < n:
            return False
        self._tokens -= n
        return True

    def force_take(self, n: int, now: float) -> None:
        """Spend ``n`` bytes even into debt (a stop goes out at once; later writes wait)."""
        self._refill(now)
        self._tokens -= n


class RateMeter:
    """Counts events in a sliding window to tell how often something happens (1/s)."""

    def __init__(self, window_s: float = 1.0) -> None:
        self.window_s = window_s
        self._times: deque[float] = deque()

    def mark(self, now: float) -> float:
        """Record an event at ``now`` (s); return the rate over the last window (1/s)."""
        self._times.append(now)
        while self._times and now - self._times[0] > self.window_s:
            self._times.popleft()
        return len(self._times) / self.window_s


#: Bytes of one full setpoint: a VEL and an RVEL frame (9 bytes each).
SETPOINT_BYTES = 18
#: Sonar readings assumed per SIP for the byte budget when the sonar is on (3 bytes each).
SONAR_READINGS_PER_SIP = 3


def sip_bytes_per_s(sip_frame_bytes: int, sonar: bool, sip_period_s: float = 0.1) -> float:
    """Bytes/s of the robot's SIP stream (frames of ``sip_frame_bytes`` without sonar)."""
    return (sip_frame_bytes + (3 * SONAR_READINGS_PER_SIP if sonar else 0)) / sip_period_s


def setpoint_budget(baud: int, utilization: float, sip_bytes: float, now: float) -> ByteBudget:
    """The link's write budget: what ``baud`` carries beside the SIPs, two setpoints of burst."""
    return ByteBudget(command_budget_bytes_per_s(baud, utilization, sip_bytes), burst=2 * SETPOINT_BYTES, now=now)


_SATURATED_ADVICE = ("robot_link.settings.command_rate_hz is above what this baud rate carries: lower it to "
                     "the capacity (or raise baud where the robot allows)")
_FAST_LOOP_ADVICE = ("the loop changes setpoints faster than the link carries; the newest is written at "
                     "command_rate_hz and older ones are replaced, not queued: nothing to change unless the "
                     "robots lag (then lower rate_hz)")


class SaturationWarning:
    """``aria.link_saturated``, once a link: setpoints asked faster than it carries, and
    whether to act (a command rate above the capacity) or not (a loop faster than the link)."""

    def __init__(self, log, baud: int, command_rate_hz: float) -> None:
        self._log, self._baud, self._command_rate_hz = log, baud, command_rate_hz
        self._said = False

    def __call__(self, requested_hz: float, capacity_hz: float) -> None:
        if self._said:
            return
        self._said = True
        advice = _SATURATED_ADVICE if requested_hz == self._command_rate_hz else _FAST_LOOP_ADVICE
        self._log.warning("aria.link_saturated", requested_hz=round(requested_hz, 1),
                          capacity_hz=round(capacity_hz, 1), baud=self._baud, detail=advice)
