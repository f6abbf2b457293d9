"""What the link reports about itself: a command it refused, and its counters."""

from __future__ import annotations

import math
from dataclasses import dataclass

from fleetctl import LinkError

#: How far past a limit a command may be and still be carried unchanged: half of
#: VEL's 1 mm/s and RVEL's 1 deg/s resolution, so rounding to the wire never turns
#: a command the core limited into a refusal.
V_TOLERANCE = 0.0005  # m/s
W_TOLERANCE = math.radians(0.5)  # rad/s


class CommandRefused(LinkError):
    """A command beyond what the robot can carry; the link stopped the robot instead.

    Limits are applied once, in the core; the link never scales a command down.
    ``v``, ``w``: the command (m/s, rad/s); ``v_max``, ``w_max``: the limits (m/s, rad/s).
    """

    def __init__(self, robot_id: str, v: float, w: float, v_max: float, w_max: float) -> None:
        self.v, self.w, self.v_max, self.w_max = v, w, v_max, w_max
        super().__init__(
            f"command refused: v={v:.4f} m/s, w={w:.4f} rad/s is beyond the robot's limits "
            f"v_max={v_max:.4f} m/s, w_max={w_max:.4f} rad/s; the robot was stopped",
            robot_id,
        )


@dataclass
class LinkCounters:
    """What the link did, for the recording."""

    sips: int = 0
    bad_sips: int = 0
    setpoints_written: int = 0
    keepalives: int = 0
    deferred_writes: int = 0  # writes postponed because the byte budget was spent
    refused: int = 0  # commands beyond the robot's limits, refused (the robot was stopped)
    write_errors: int = 0  # writes that failed (each also loses the link or raises)
    reconnects: int = 0
    lost: int = 0
    command_timeouts: int = 0  # robots stopped because no send came within the command timeout


#: The counters RobotStatus.detail carries, as in link_counters().
_SUMMARY = ("frames", "bad_checksum", "resyncs", "rejected", "timeouts", "refused", "write_errors", "reconnects",
            "command_timeouts")


def summary(counters: dict[str, int]) -> str:
    """``frames=1234 bad_checksum=0 resyncs=1 ...``: the link's health in one line."""
    return " ".join(f"{key}={counters.get(key, 0)}" for key in _SUMMARY)
