"""ARIA packet framing, argument encoding and checksum (aria-protocol.md §1, §3).

A frame is ``FA FB N payload CK_HI CK_LO`` with ``N = len(payload) + 2``. Command
arguments are little-endian magnitudes with a sign in the type byte, while the
checksum goes out high byte first.
"""

from __future__ import annotations

from enum import IntEnum

HEADER = b"\xfa\xfb"
HEADER1 = 0xFA
HEADER2 = 0xFB
#: Largest count byte we accept or send: the protocol keeps frames within ~200 bytes.
MAX_COUNT = 200
#: Smallest count byte: one payload byte plus the two checksum bytes.
MIN_COUNT = 3
#: Largest payload that fits under MAX_COUNT.
MAX_PAYLOAD = MAX_COUNT - 2

ARG_INT = 0x3B
ARG_NEGINT = 0x1B
ARG_STR = 0x2B
#: Integer arguments are 16-bit magnitudes; -32768 cannot be sent as a magnitude.
INT_ARG_MAX = 32767
#: ARIA refuses strings over 199 characters; with command, type and length bytes a
#: string must also fit a MAX_COUNT frame, which leaves 195.
STR_ARG_MAX = MAX_PAYLOAD - 3
#: VEL2 wheel counts are signed bytes; ARIA sends +128 as -128, so stop at 127.
VEL2_COUNT_MAX = 127


class Command(IntEnum):
    """Client-to-robot command numbers (ArCommands.h). PULSE/OPEN/CLOSE alias SYNC0-2."""

    SYNC0 = 0
    PULSE = 0
    SYNC1 = 1
    OPEN = 1
    SYNC2 = 2
    CLOSE = 2
    POLLING = 3
    ENABLE = 4
    SETA = 5
    SETV = 6
    SETO = 7
    MOVE = 8
    ROTATE = 9
    SETRV = 10
    VEL = 11
    HEAD = 12
    DHEAD = 13
    SAY = 15
    CONFIG = 18
    ENCODER = 19
    RVEL = 21
    DCHEAD = 22
    SETRA = 23
    SONAR = 28
    STOP = 29
    DIGOUT = 30
    VEL2 = 32
    IOREQUEST = 40
    BUMPSTALL = 44
    HOSTBAUD = 50
    E_STOP = 55
    BATTERYINFO = 62


class PacketType(IntEnum):
    """Robot-to-client packet types (first payload byte)."""

    SYNC0 = 0x00
    SYNC1 = 0x01
    SYNC2 = 0x02
    CONFIG = 0x20
    SIP_STOPPED = 0x32
    SIP_MOVING = 0x33
    RESET_FE = 0xFE
    RESET = 0xFF


SIP_TYPES = frozenset({PacketType.SIP_STOPPED, PacketType.SIP_MOVING})
RESET_TYPES = frozenset({PacketType.RESET, PacketType.RESET_FE})
#: Every robot-to-client type aria-protocol.md names: SYNC echoes and the SYNC2
#: reply, CONFIGpac, the SIP family (ARIA times any 0x3_ type as a SIP), AMRISim's
#: SIMSTAT 0x62, the old AmigoBot's playlist 0xD0 and the reset types. ENCODERpac
#: and IOpac come only on request, which the link never makes.
SERVER_TYPES = frozenset({0x00, 0x01, 0x02, 0x20, *range(0x30, 0x40), 0x62, 0xD0, 0xFE, 0xFF})
#: A SIP's fixed part runs from the type byte through the sonar count (§4).
SIP_FIXED_BYTES = 20
#: Offset of the SIP's sonar count, whose readings follow at 3 bytes each.
SIP_SONAR_COUNT_AT = 19
#: The SYNC2 reply: type byte and three NUL-terminated strings (§2).
SYNC2_MIN_PAYLOAD = 4


def plausible_server_frame(buf: bytes | bytearray, count: int) -> bool:
    """False if the robot cannot have sent a frame that starts like ``buf``.

    ``buf`` begins at the ``FA`` of a frame whose count byte is ``count`` and may
    hold only part of it; what it holds is judged against aria-protocol.md: a
    known server type, and the least length of a SIP (fixed part plus its sonar
    readings) or of a SYNC2 reply. Decides nothing it cannot see yet.
    """
    if len(buf) < 4:
        return True
    ptype, size = buf[3], count - 2
    if ptype not in SERVER_TYPES:
        return False
    if ptype in SIP_TYPES:
        if size < SIP_FIXED_BYTES:
            return False
        at = 3 + SIP_SONAR_COUNT_AT
        return len(buf) <= at or size >= SIP_FIXED_BYTES + 3 * buf[at]
    if ptype == PacketType.SYNC2:
        return size >= SYNC2_MIN_PAYLOAD
    return True


def checksum(payload: bytes) -> int:
    """ARIA's 16-bit checksum of ``payload`` (type/command byte through last data byte).

    Big-endian byte pairs are summed mod 2**16; an odd last byte is XORed into the
    low byte. No end-around carry: this is not the IP checksum.
    """
    c = 0
    n = len(payload) - len(payload) % 2
    for i in range(0, n, 2):
        c = (c + ((payload[i] << 8) | payload[i + 1])) & 0xFFFF
    if len(payload) % 2:
        c ^= payload[-1]
    return c


def frame(payload: bytes) -> bytes:
    """Wrap ``payload`` in header, count and checksum (high byte first)."""
    if not 1 <= len(payload) <= MAX_PAYLOAD:
        raise ValueError(f"payload must be 1..{MAX_PAYLOAD} bytes, got {len(payload)}")
    c = checksum(payload)
    return HEADER + bytes([len(payload) + 2]) + payload + bytes([c >> 8, c & 0xFF])


def verify(data: bytes) -> bool:
    """True if ``data`` is exactly one well-formed frame with a correct checksum."""
    if len(data) < 3 + MIN_COUNT or data[:2] != HEADER:
        return False
    n = data[2]
    if not MIN_COUNT <= n <= MAX_COUNT or len(data) != 3 + n:
        return False
    return checksum(data[3:-2]) == (data[-2] << 8) | data[-1]


def clamp_int(value: float) -> int:
    """Round to the nearest integer and clamp to the argument range ±32767."""
    return max(-INT_ARG_MAX, min(INT_ARG_MAX, round(value)))


def int_arg(value: float) -> bytes:
    """Encode an integer argument: type byte then 16-bit LE magnitude (clamped)."""
    v = clamp_int(value)
    kind = ARG_INT if v >= 0 else ARG_NEGINT
    m = abs(v)
    return bytes([kind, m & 0xFF, m >> 8])


def str_arg(text: str | bytes) -> bytes:
    """Encode a string argument: 0x2B, length byte, characters (no terminator)."""
    raw = text.encode("latin-1") if isinstance(text, str) else bytes(text)
    if len(raw) > STR_ARG_MAX:
        raise ValueError(f"string argument longer than {STR_ARG_MAX} bytes")
    return bytes([ARG_STR, len(raw)]) + raw


def command(cmd: int, arg: int | float | str | bytes | None = None) -> bytes:
    """A complete command frame; ``arg`` is an integer (clamped), a string or None."""
    payload = bytes([int(cmd)])
    if isinstance(arg, (str, bytes)):
        payload += str_arg(arg)
    elif arg is not None:
        payload += int_arg(arg)
    return frame(payload)


def vel2_word(left_count: int, right_count: int) -> int:
    """ARIA's VEL2 word ``(left << 8) + (right & 0xFF)`` as a signed 16-bit value.

    Counts are clamped to ±127 (ARIA's +128 wraps to -128; ours does not).
    """
    left = max(-VEL2_COUNT_MAX, min(VEL2_COUNT_MAX, int(left_count)))
    right = max(-VEL2_COUNT_MAX, min(VEL2_COUNT_MAX, int(right_count)))
    return (left << 8) + (right & 0xFF)


def vel2(left_mm_s: float, right_mm_s: float, divisor_mm_s: float = 20.0) -> bytes:
    """VEL2 frame for wheel speeds in mm/s (one count = ``divisor_mm_s``, 20 on AmigoBots)."""
    word = vel2_word(round(left_mm_s / divisor_mm_s), round(right_mm_s / divisor_mm_s))
    return command(Command.VEL2, word)


def decode_vel2(value: int) -> tuple[int, int]:
    """(left, right) counts from a decoded VEL2 argument (signed, as :func:`decode_command` gives)."""
    word = value & 0xFFFF
    left, right = word >> 8, word & 0xFF
    return (left - 256 if left > 127 else left, right - 256 if right > 127 else right)


def decode_command(payload: bytes) -> tuple[int, int | str | bytes | None]:
    """Split a command payload into (command number, argument).

    The argument is an int (sign from the type byte), a str (trusting the length
    byte, tolerating ARIA's extra NUL), None when absent, or the raw bytes of an
    argument type we do not know.
    """
    if not payload:
        raise ValueError("empty payload")
    cmd, rest = payload[0], payload[1:]
    if not rest:
        return cmd, None
    kind = rest[0]
    if kind in (ARG_INT, ARG_NEGINT) and len(rest) >= 3:
        magnitude = rest[1] | (rest[2] << 8)
        return cmd, magnitude if kind == ARG_INT else -magnitude
    if kind == ARG_STR and len(rest) >= 2 and len(rest) - 2 >= rest[1]:
        return cmd, rest[2 : 2 + rest[1]].decode("latin-1")
    return cmd, bytes(rest)
