"""The AmigoBot's drive: how fast it goes and how it ramps to a setpoint.

The one copy of the robot's motion. The ARIA link describes its robots with it
(``AriaRobotLink.describe().motion``: the preflight and ``replay --compare-sim`` drive
their simulated robots through it) and ``tools/amigobot_emulator.py`` moves its robots
with it. The figures are MobileSim's stock AmigoBot models (aria-protocol.md §3,
"Dynamics"): the simulator's stand-ins for the real bases, not measurements.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace


def ramp(current: float, target: float, up: float, down: float, dt: float) -> float:
    """One step of a firmware ramp towards ``target``: at ``up`` when speeding up, ``down``
    when slowing down (or reversing through zero)."""
    speeding_up = abs(target) > abs(current) and current * target >= 0
    step = (up if speeding_up else down) * dt
    if abs(target - current) <= step:
        return target
    return current + math.copysign(step, target - current)


@dataclass(frozen=True)
class Dynamics:
    """An AmigoBot's drive, SI: m/s, rad/s, m/s², rad/s². Defaults: MobileSim's amigo.

    max_v, max_w: the firmware's top speeds (it clips VEL and RVEL to them).
    accel, decel, rot_accel, rot_decel: the ramps towards a setpoint (SETA, SETRA).
    estop_decel, estop_rot_decel: E_STOP's, which override the normal deceleration.
    accel_top, rot_accel_top: the FLASH TOP (de)acceleration limits of the CONFIGpac; SETA
        and SETRA are capped at them, so they cover the decelerations (raised to them).
    """

    max_v: float = 0.5
    max_w: float = 0.87
    accel: float = 0.3
    decel: float = 0.75
    rot_accel: float = 0.87
    rot_decel: float = 2.5
    estop_decel: float = 2.0
    estop_rot_decel: float = 6.0
    accel_top: float = 1.0  # 1000 mm/s²
    rot_accel_top: float = math.radians(300.0)  # 300 deg/s²

    def __post_init__(self) -> None:
        object.__setattr__(self, "accel_top", max(self.accel_top, self.accel, self.decel))
        object.__setattr__(self, "rot_accel_top", max(self.rot_accel_top, self.rot_accel, self.rot_decel))

    def follow(self, drive: tuple[float, float], setpoint: tuple[float, float], dt: float) -> tuple[float, float]:
        """(v, w) ``dt`` s after driving ``drive`` towards ``setpoint``, on the ramps."""
        return (ramp(drive[0], setpoint[0], self.accel, self.decel, dt),
                ramp(drive[1], setpoint[1], self.rot_accel, self.rot_decel, dt))

    def halt(self, drive: tuple[float, float], dt: float) -> tuple[float, float]:
        """(v, w) ``dt`` s after driving ``drive`` under an E_STOP."""
        return (ramp(drive[0], 0.0, 0.0, self.estop_decel, dt),
                ramp(drive[1], 0.0, 0.0, self.estop_rot_decel, dt))

    def with_ramps(self, accel: float | None = None, decel: float | None = None,
                   rot_accel: float | None = None, rot_decel: float | None = None) -> Dynamics:
        """These dynamics after SETA (accel, decel) and SETRA (rot_accel, rot_decel), as the
        firmware takes them: whole mm/s² and deg/s², capped at the TOP values; None keeps one."""
        new = {}
        for name, value, top, whole in (("accel", accel, self.accel_top, _whole_mm),
                                        ("decel", decel, self.accel_top, _whole_mm),
                                        ("rot_accel", rot_accel, self.rot_accel_top, _whole_deg),
                                        ("rot_decel", rot_decel, self.rot_accel_top, _whole_deg)):
            if value is not None:
                new[name] = min(whole(value), top)
        return replace(self, **new)


def _whole_mm(x: float) -> float:
    return round(x * 1000.0) / 1000.0


def _whole_deg(x: float) -> float:
    return math.radians(round(math.degrees(x)))


AMIGO_DYNAMICS = Dynamics()
#: amigo-sh: faster, the rest inherited from amigo (as in MobileSim's models).
AMIGO_SH_DYNAMICS = Dynamics(max_v=0.75)
DYNAMICS = {"amigo": AMIGO_DYNAMICS, "amigo-sh": AMIGO_SH_DYNAMICS}
