"""AmigoBot models and the SI <-> protocol unit edge (aria-protocol.md §3, §4).

Command arguments are physical units (mm/s, deg/s) on every model; only the data
the robot sends back (SIPs) is scaled by the model's conversion factors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class RobotModel:
    """Conversion factors and limits of one AmigoBot firmware generation.

    dist_conv_mm: mm per SIP position unit.
    vel_conv_mm_s: mm/s per SIP wheel-velocity unit.
    angle_conv_rad: rad per SIP heading unit (4096 per turn; ARIA's .p files round it).
    diff_conv: rad/s of rotation per mm/s of half the wheel-speed difference.
    vel2_divisor_mm_s: mm/s per VEL2 wheel count.
    abs_max_trans_mm_s / abs_max_rot_deg_s: ARIA's client-side ceilings, used when
        the robot sends no CONFIGpac.
    sip_payload_bytes: payload of a SIP without sonar readings.
    """

    subclass: str
    dist_conv_mm: float
    vel_conv_mm_s: float
    angle_conv_rad: float = 2 * math.pi / 4096
    diff_conv: float = 0.011
    vel2_divisor_mm_s: float = 20.0
    abs_max_trans_mm_s: float = 1000.0
    abs_max_rot_deg_s: float = 300.0
    sip_payload_bytes: int = 25

    @property
    def sip_frame_bytes(self) -> int:
        """Bytes on the wire of one SIP without sonar readings (header, count, checksum)."""
        return self.sip_payload_bytes + 5


AMIGO = RobotModel("amigo", dist_conv_mm=0.5083, vel_conv_mm_s=0.6154, sip_payload_bytes=25)
AMIGO_SH = RobotModel("amigo-sh", dist_conv_mm=1.0, vel_conv_mm_s=1.0, sip_payload_bytes=28)
MODELS = {m.subclass: m for m in (AMIGO, AMIGO_SH)}


def model_for_subclass(subclass: str) -> RobotModel | None:
    """The model a SYNC2 subclass names (``amigo-sh-tim5xx`` is an amigo-sh), or None."""
    s = subclass.strip().lower()
    if s == "amigo":
        return AMIGO
    if s.startswith("amigo-sh"):
        return AMIGO_SH
    return None


#: (m/s, rad/s) steps a command is carried in: VEL takes whole mm/s, RVEL whole deg/s.
COMMAND_RESOLUTION = (0.001, math.radians(1.0))


def vel_mm_s(v: float) -> int:
    """VEL argument (mm/s) for a forward speed in m/s."""
    return round(v * 1000.0)


def rvel_deg_s(w: float) -> int:
    """RVEL argument (deg/s, + = counter-clockwise) for a turn rate in rad/s."""
    return round(math.degrees(w))


def wrap_angle(theta: float) -> float:
    """theta (rad) wrapped to [-pi, pi)."""
    return (theta + math.pi) % (2 * math.pi) - math.pi
