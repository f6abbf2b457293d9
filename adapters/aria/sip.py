"""Decoding of robot-to-client packets: SIP, SYNC2 reply, CONFIGpac (aria-protocol.md §2, §4).

Everything here stays in robot units; :mod:`odometry` and the link convert to SI.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from fleetctl_adapters.aria.packet import SIP_TYPES, PacketType

#: Offset of the sonar count in a SIP payload; the fixed part before it is 20 bytes.
_SONAR_COUNT_AT = 19
_FIXED = struct.Struct("<BHHhhhBHhHBB")  # type .. sonar count (20 bytes)


@dataclass(frozen=True, slots=True)
class Sip:
    """One standard SIP (type 0x32/0x33), raw robot units.

    x, y: 15-bit odometry counters (DistConvFactor units, wrap at 32768).
    th: heading counter (4096 per turn). left_vel, right_vel: VelConvFactor units.
    battery_dv: battery in 0.1 V (BATTERYX10 when the SIP carries it, else BATTERY).
    stall_bumpers: bit 0 left stalled, bit 8 right stalled. flags: bit 0 motors enabled.
    sonar: (number, range units) of the new readings in this SIP.
    """

    moving: bool
    x: int
    y: int
    th: int
    left_vel: int
    right_vel: int
    battery_dv: int
    stall_bumpers: int
    control: int
    flags: int
    compass: int
    sonar: tuple[tuple[int, int], ...]

    @property
    def left_stalled(self) -> bool:
        return bool(self.stall_bumpers & 0x0001)

    @property
    def right_stalled(self) -> bool:
        return bool(self.stall_bumpers & 0x0100)

    @property
    def motors_enabled(self) -> bool:
        return bool(self.flags & 0x0001)


def is_sip(payload: bytes) -> bool:
    return bool(payload) and payload[0] in SIP_TYPES


def parse_sip(payload: bytes) -> Sip:
    """Decode a SIP payload; raises ValueError if it is too short for its own counts."""
    if not is_sip(payload):
        raise ValueError("not a SIP")
    if len(payload) < _FIXED.size:
        raise ValueError(f"SIP too short: {len(payload)} bytes")
    typ, x, y, th, lv, rv, bat, stall, control, flags, compass, n = _FIXED.unpack_from(payload)
    end = _FIXED.size + 3 * n
    if len(payload) < end:
        raise ValueError(f"SIP claims {n} sonar readings but has {len(payload)} bytes")
    sonar = tuple(struct.unpack_from("<BH", payload, _FIXED.size + 3 * i) for i in range(n))
    # After the sonar: GRIP, ANPORT, ANALOG, DIGIN, DIGOUT (5 bytes), then AmigoSH's BATTERYX10.
    batx10_at = end + 5
    if len(payload) >= batx10_at + 2:
        (bat,) = struct.unpack_from("<H", payload, batx10_at)
    return Sip(
        moving=typ == PacketType.SIP_MOVING,
        x=x & 0x7FFF,
        y=y & 0x7FFF,
        th=th,
        left_vel=lv,
        right_vel=rv,
        battery_dv=bat,
        stall_bumpers=stall,
        control=control,
        flags=flags,
        compass=compass,
        sonar=sonar,
    )


def split_strings(data: bytes) -> list[str]:
    """NUL-terminated strings (robot-to-client packets have no length prefix)."""
    parts = bytes(data).split(b"\x00")
    if parts and parts[-1] == b"":
        parts.pop()
    return [p.decode("latin-1") for p in parts]


@dataclass(frozen=True, slots=True)
class Identity:
    """The three strings of the SYNC2 reply."""

    name: str
    robot_class: str
    subclass: str


def parse_sync2(payload: bytes) -> Identity:
    """Name, class and subclass from a SYNC2 reply; raises ValueError if any is missing."""
    if not payload or payload[0] != PacketType.SYNC2:
        raise ValueError("not a SYNC2 reply")
    strings = split_strings(payload[1:])
    if len(strings) < 3:
        raise ValueError(f"SYNC2 reply has {len(strings)} strings, expected 3")
    return Identity(*strings[:3])


@dataclass(frozen=True, slots=True)
class RobotConfig:
    """The leading CONFIGpac fields the driver uses (robot units: mm, deg, ms, 0.1 V)."""

    robot_type: str
    subtype: str
    serial: str
    rot_vel_top_deg_s: int
    trans_vel_top_mm_s: int
    rot_acc_top_deg_s2: int
    trans_acc_top_mm_s2: int
    name: str
    sip_cycle_ms: int
    watchdog_ms: int | None


class _Cursor:
    def __init__(self, data: bytes, at: int) -> None:
        self.data, self.at = data, at

    def string(self) -> str:
        end = self.data.index(0, self.at)
        text = self.data[self.at : end].decode("latin-1")
        self.at = end + 1
        return text

    def u8(self) -> int:
        self.at += 1
        return self.data[self.at - 1]

    def i16(self) -> int:
        (v,) = struct.unpack_from("<h", self.data, self.at)
        self.at += 2
        return v


def parse_config(payload: bytes) -> RobotConfig:
    """Decode a CONFIGpac (type 0x20) up to WATCHDOG; raises ValueError if truncated."""
    if not payload or payload[0] != PacketType.CONFIG:
        raise ValueError("not a CONFIGpac")
    c = _Cursor(bytes(payload), 1)
    try:
        rtype, sub, serial = c.string(), c.string(), c.string()
        c.u8()  # 4MOTS
        rot_top, trans_top, rot_acc, trans_acc = c.i16(), c.i16(), c.i16(), c.i16()
        c.i16()  # PWMMAX
        name = c.string()
        sip_cycle = c.u8()
    except (ValueError, IndexError, struct.error) as exc:
        raise ValueError(f"CONFIGpac truncated: {exc}") from exc
    return RobotConfig(
        rtype, sub, serial, rot_top, trans_top, rot_acc, trans_acc, name, sip_cycle, _watchdog_ms(c)
    )


def _watchdog_ms(c: _Cursor) -> int | None:
    """WATCHDOG (ms), after HOSTBAUD .. REVCOUNT; None if the packet ends before it."""
    try:
        c.u8(), c.u8()  # HOSTBAUD, AUX1BAUD
        c.i16(), c.i16(), c.u8()  # HASGRIPPER, FRONTSONAR, REARSONAR
        c.i16(), c.i16()  # LOWBATTERY, REVCOUNT
        return c.i16()
    except (IndexError, struct.error):
        return None
