"""What a robot last reported in its SIPs, and the RobotStatus the link builds from it.

Odometry runs on across sessions: after a reconnect it continues from the last pose
reported (motion during the outage is not counted), whatever the robot's counters did.
The link holds its state lock around every call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from fleetctl_adapters.aria.odometry import OdometryTracker, compose, inverse, wheel_velocities
from fleetctl_adapters.aria.sip import Sip

from fleetctl import RobotStatus

Pose = tuple[float, float, float]


@dataclass
class Reported:
    """The robot's side of the link: its last SIP's readings and whether the link is lost."""

    lost: bool = False
    last_sip_t: float | None = None  # monotonic s of the newest SIP
    odometry: Pose | None = None  # m, m, rad: odometry frame, continued across sessions
    wheels: tuple[float, float] | None = None  # (left, right) m/s
    battery_v: float | None = None
    stalled: bool = False
    motors_enabled: bool = False
    detail: str = "not connected"
    _base: Pose = (0.0, 0.0, 0.0)
    _tracker: OdometryTracker | None = field(default=None, repr=False)

    def start(self, tracker: OdometryTracker, first: Sip, now: float, detail: str) -> None:
        """A new session whose first SIP is ``first``: odometry goes on from the last pose."""
        pose = tracker.update(first)
        self._base = (0.0, 0.0, 0.0) if self.odometry is None else compose(self.odometry, inverse(pose))
        self._tracker = tracker
        self.lost, self.detail = False, detail
        self._take(first, now, pose)

    def take(self, sip: Sip, now: float) -> None:
        """One more SIP of the running session."""
        self._take(sip, now, self._tracker.update(sip))

    def _take(self, sip: Sip, now: float, pose: Pose) -> None:
        self.odometry = compose(self._base, pose)
        self.wheels = wheel_velocities(sip, self._tracker.model)
        self.battery_v = sip.battery_dv / 10.0
        self.stalled = sip.left_stalled or sip.right_stalled
        self.motors_enabled = sip.motors_enabled
        self.last_sip_t = now

    def lose(self, detail: str) -> None:
        """The link failed: wheels and motors unknown now; odometry stays the last known."""
        self.lost, self.detail = True, detail
        self.wheels, self.motors_enabled = None, False

    def status(self, now: float, up: bool, sip_timeout_s: float, summary: str, counters: dict) -> RobotStatus:
        """The link's status at ``now``: connected while ``up`` and SIPs keep coming."""
        age = now - self.last_sip_t if self.last_sip_t is not None else math.inf
        return RobotStatus(
            connected=up and not self.lost and age <= sip_timeout_s,
            lost=self.lost,
            link_age_s=age,
            odometry=self.odometry,
            wheel_velocities=self.wheels,
            battery_v=self.battery_v,
            stalled=self.stalled,
            motors_enabled=self.motors_enabled,
            detail=f"{self.detail}; {summary}",
            counters=counters,
        )
