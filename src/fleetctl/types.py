"""The data that crosses the adapter boundary. SI units, control frame.

The control frame is planar: x, y in metres, heading theta in radians,
counter-clockwise from +x. Times are host monotonic nanoseconds
(``time.monotonic_ns()`` or the simulated clock that stands in for it).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True, slots=True)
class BodyPose:
    """One tracked body, mapped to the control frame.

    x, y: m, control frame (the robot's wheel-axis midpoint).
    theta: rad, control frame.
    valid: False when the source is not tracking the body; the pose must not be used.
    """

    x: float
    y: float
    theta: float
    valid: bool = True


@dataclass(frozen=True, slots=True)
class PoseFrame:
    """Every body a pose source delivers at one capture instant.

    bodies: keyed by the body name the fleet file gives each robot (``robot.body``).
    capture_ns: host monotonic ns at which the poses were measured (mid-exposure
        for a mocap system), so ``now - capture_ns`` is the pose's age.
    receive_ns: host monotonic ns at which the frame reached the host.
    frame_number: the source's frame counter (monotonic within a session).
    latency: named latencies of this frame, in seconds (e.g. camera, software,
        transit), as the source measured them.
    """

    bodies: Mapping[str, BodyPose]
    capture_ns: int
    receive_ns: int
    frame_number: int = 0
    latency: Mapping[str, float] = field(default_factory=dict)


class BodyArrays(Mapping):
    """A frame's bodies as arrays: ``names`` (k), ``pose`` (k×3: x, y m, θ rad, control
    frame) and ``valid`` (k), read as a Mapping of :class:`BodyPose` on demand. A consumer
    that knows it (the loop) takes ``arrays()`` and never builds the objects."""

    __slots__ = ("names", "pose", "valid", "_index")

    def __init__(self, names: tuple[str, ...], pose: Any, valid: Any, index: dict[str, int] | None = None):
        self.names, self.pose, self.valid = names, pose, valid
        self._index = {name: k for k, name in enumerate(names)} if index is None else index

    def arrays(self) -> tuple[tuple[str, ...], Any, Any]:
        return self.names, self.pose, self.valid

    def __getitem__(self, name: str) -> BodyPose:
        k = self._index[name]
        x, y, th = self.pose[k]
        return BodyPose(float(x), float(y), float(th), bool(self.valid[k]))

    def __iter__(self) -> Iterator[str]:
        return iter(self.names)

    def __len__(self) -> int:
        return len(self.names)

    def __contains__(self, name: object) -> bool:
        return name in self._index


#: A frame holding nothing, for a source that has not received anything yet.
EMPTY_FRAME = PoseFrame(bodies={}, capture_ns=-(2**62), receive_ns=-(2**62), frame_number=-1)


@dataclass(frozen=True, slots=True)
class RobotStatus:
    """What a robot link knows about its robot.

    connected: the link is open and the robot answers.
    lost: the link was up and the robot stopped answering (or a write failed).
    link_age_s: s since the last message from the robot (inf if none yet).
    odometry: (x m, y m, theta rad) in the robot's own odometry frame, if reported.
    wheel_velocities: (left, right) in m/s, if reported.
    battery_v: battery voltage in V, if reported.
    stalled: a wheel reports a stall.
    motors_enabled: the robot reports its motors enabled.
    detail: a short human-readable note (last error, robot model, ...).
    counters: the link's cumulative counters (errors by kind, frames, bytes), if it keeps any.
    """

    connected: bool = False
    lost: bool = False
    link_age_s: float = math.inf
    odometry: tuple[float, float, float] | None = None
    wheel_velocities: tuple[float, float] | None = None
    battery_v: float | None = None
    stalled: bool = False
    motors_enabled: bool = False
    detail: str = ""
    counters: Mapping[str, int] | None = None
