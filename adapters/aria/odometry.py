"""Odometry from SIP counters: 15-bit X/Y unwrapping and 4096-per-turn heading.

X/Y wrap at 32768 units (16.66 m on an ``amigo``); each SIP's change is taken as
the shortest signed 15-bit step, which is ARIA's ±0x1000 rule widened to the
largest unambiguous step (8 m per SIP on an amigo, far above any AmigoBot speed).
The first SIP's counters are read as signed 15-bit values, so a robot just past
its origin on the negative side starts near zero, not at +16 m.
"""

from __future__ import annotations

import math

from fleetctl_adapters.aria.sip import Sip
from fleetctl_adapters.aria.units import RobotModel, wrap_angle

_XY_MOD = 1 << 15
_TH_MOD = 4096


def _signed(value: int, modulus: int) -> int:
    """``value`` reduced to [-modulus/2, modulus/2)."""
    value %= modulus
    return value - modulus if value >= modulus // 2 else value


class OdometryTracker:
    """Accumulates SIP counters into a continuous pose in the robot's odometry frame."""

    def __init__(self, model: RobotModel) -> None:
        self.model = model
        self._last: tuple[int, int, int] | None = None
        self._units = (0, 0, 0)  # unwrapped x, y, th counters

    def reset(self) -> None:
        """Start again from the next SIP (after SETO or a reconnect)."""
        self._last = None
        self._units = (0, 0, 0)

    @property
    def started(self) -> bool:
        return self._last is not None

    def update(self, sip: Sip) -> tuple[float, float, float]:
        """Fold in one SIP; return (x m, y m, theta rad in [-pi, pi))."""
        raw = (sip.x & 0x7FFF, sip.y & 0x7FFF, sip.th)
        if self._last is None:
            self._units = (_signed(raw[0], _XY_MOD), _signed(raw[1], _XY_MOD), _signed(raw[2], _TH_MOD))
        else:
            ux, uy, uth = self._units
            lx, ly, lth = self._last
            self._units = (
                ux + _signed(raw[0] - lx, _XY_MOD),
                uy + _signed(raw[1] - ly, _XY_MOD),
                uth + _signed(raw[2] - lth, _TH_MOD),
            )
        self._last = raw
        return self.pose()

    def pose(self) -> tuple[float, float, float]:
        """The current pose: (x m, y m, theta rad in [-pi, pi))."""
        ux, uy, uth = self._units
        mm = self.model.dist_conv_mm
        return ux * mm / 1000.0, uy * mm / 1000.0, wrap_angle(uth * self.model.angle_conv_rad)


def wheel_velocities(sip: Sip, model: RobotModel) -> tuple[float, float]:
    """(left, right) wheel speeds in m/s."""
    k = model.vel_conv_mm_s / 1000.0
    return sip.left_vel * k, sip.right_vel * k


def compose(base: tuple[float, float, float], rel: tuple[float, float, float]) -> tuple[float, float, float]:
    """``rel`` (a pose in a session's odometry frame) expressed in the frame of ``base``'s parent."""
    bx, by, bth = base
    x, y, th = rel
    c, s = math.cos(bth), math.sin(bth)
    return bx + c * x - s * y, by + s * x + c * y, wrap_angle(bth + th)


def inverse(pose: tuple[float, float, float]) -> tuple[float, float, float]:
    """The pose that composed after ``pose`` gives the identity."""
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    return -c * x - s * y, s * x - c * y, -th
