"""NatNet protocol constants, versions and the decode error (natnet.md §1–2).

Everything on the wire is little endian and packed; every datagram is a 4-byte
header (uint16 message id, uint16 payload length) followed by the payload.
"""

from __future__ import annotations

import struct
from enum import IntEnum
from typing import NamedTuple

#: Motive's defaults (natnet.md §1.1).
DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
DEFAULT_MULTICAST_GROUP = "239.255.42.99"

#: Receive buffer size in bytes: a payload length is a uint16, so 4 + 65535 at most.
MAX_DATAGRAM = 4 + 0xFFFF

HEADER = struct.Struct("<HH")


class MessageId(IntEnum):
    """Message ids of NatNetTypes.h; NAT_UNRECOGNIZED_REQUEST is decimal 100."""

    CONNECT = 0
    SERVERINFO = 1
    REQUEST = 2
    RESPONSE = 3
    REQUEST_MODELDEF = 4
    MODELDEF = 5
    REQUEST_FRAMEOFDATA = 6
    FRAMEOFDATA = 7
    MESSAGESTRING = 8
    DISCONNECT = 9
    KEEPALIVE = 10
    DISCONNECTBYTIMEOUT = 11
    ECHOREQUEST = 12
    ECHORESPONSE = 13
    DISCOVERY = 14
    UNRECOGNIZED_REQUEST = 100


KNOWN_IDS = frozenset(int(m) for m in MessageId)


class Version(NamedTuple):
    """A NatNet (bitstream) version; compares as a tuple, so ``v >= (4, 1)`` works."""

    major: int
    minor: int
    build: int = 0
    revision: int = 0

    @classmethod
    def parse(cls, value: str | tuple[int, ...] | Version) -> Version:
        """``"4.1"``, ``"3.0.0.0"``, ``(2, 10)`` or a Version -> Version."""
        if isinstance(value, str):
            parts = tuple(int(p) for p in value.strip().split("."))
        else:
            parts = tuple(int(p) for p in value)
        if not 2 <= len(parts) <= 4 or any(p < 0 or p > 255 for p in parts):
            raise ValueError(f"not a NatNet version: {value!r}")
        return cls(*parts)

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.build}.{self.revision}"


#: Frame layouts this decoder knows: NatNet 2.0 up to (not including) 5.0.
#: Tested on real 2.5–3.0 captures and on 4.0–4.2 frames built from the tables.
OLDEST_VERSION = Version(2, 0)
NEWEST_MAJOR = 4


def supported(version: tuple[int, ...]) -> bool:
    """True when ``version`` has a frame layout this decoder knows."""
    return OLDEST_VERSION <= tuple(version) and version[0] <= NEWEST_MAJOR


#: The kinds of bad datagram that are counted and dropped (the keys of ``status()``).
ERROR_KINDS = ("truncated", "oversized", "unknown_id", "wrong_version", "garbage")


class DecodeError(ValueError):
    """A datagram that cannot be decoded; ``kind`` is one of :data:`ERROR_KINDS`.

    truncated: shorter than its header says, or its counts run past its end.
    oversized: longer than its header says (bytes after the payload).
    unknown_id: a message id NatNet does not define.
    wrong_version: the layout of the negotiated version does not fit exactly
        (bytes left over, a non-zero end-of-data tag, a section byte count that
        disagrees), or no supported version is known.
    garbage: too short for a header, a negative count, or otherwise nonsense.
    """

    def __init__(self, kind: str, message: str) -> None:
        if kind not in ERROR_KINDS:
            raise ValueError(f"unknown decode error kind {kind!r}")
        self.kind = kind
        super().__init__(f"{kind}: {message}")


def split_header(datagram: bytes) -> tuple[int, int]:
    """(message id, payload length) of a whole datagram, its length checked.

    :raises DecodeError: garbage (< 4 bytes), truncated or oversized (the
        datagram's length is not 4 + payload length), unknown_id.
    """
    if len(datagram) < 4:
        raise DecodeError("garbage", f"{len(datagram)} bytes, shorter than a header")
    msg_id, size = HEADER.unpack_from(datagram)
    if len(datagram) < 4 + size:
        raise DecodeError("truncated", f"{len(datagram)} bytes, header says {4 + size}")
    if len(datagram) > 4 + size:
        raise DecodeError("oversized", f"{len(datagram)} bytes, header says {4 + size}")
    if msg_id not in KNOWN_IDS:
        raise DecodeError("unknown_id", f"message id {msg_id}")
    return msg_id, size


def packet(msg_id: int, payload: bytes = b"") -> bytes:
    """A datagram: header plus payload (client requests)."""
    return HEADER.pack(msg_id, len(payload)) + payload
