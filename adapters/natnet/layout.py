"""Which fields a NatNet version carries (natnet.md §3.2, §3.3, §3.6), and the
precompiled structs that read them.

One :class:`Layout` per (major, minor), built once and cached, so the per-frame
code only tests booleans.
"""

from __future__ import annotations

import struct
from functools import lru_cache

from fleetctl_adapters.natnet.protocol import DecodeError, Version, supported

I32 = struct.Struct("<i")
I32X2 = struct.Struct("<ii")
I32X3 = struct.Struct("<iii")
#: A frame's first 16 bytes: message id, payload length, frame number, then the
#: first section's count and the next int32 (the other-marker count before 4.1,
#: when there are no marker sets).
HEAD = struct.Struct("<HHiii")
XYZ = struct.Struct("<3f")
#: A rigid body from 3.0 on: id, x y z, qx qy qz qw, mean error, params (38 bytes).
#: The int16 params are read as unsigned bits.
RIGID_BODY = struct.Struct("<i3f4ffH")
#: The head of a 2.x rigid body: id, x y z, qx qy qz qw (its marker list follows).
RIGID_BODY_HEAD = struct.Struct("<i3f4f")
F32 = struct.Struct("<f")
F32_H = struct.Struct("<fh")
#: Asset rigid body (4.1+): id, pos, quat, mean error, params (38 bytes).
ASSET_BODY = RIGID_BODY
#: Asset marker (4.1+): id, pos, size, params, residual (26 bytes).
ASSET_MARKER = struct.Struct("<i3ffhf")


class Layout:
    """The per-version shape of a frame of data.

    Suffix fields, in wire order: [latency f32 (< 3.0)], timecode u32, subframe
    u32, [timestamp f32 (2.6) / f64 (2.7+)], [3 × u64 ticks (3.0+)],
    [precision s, fraction u32 (4.1+)], [params i16 (2.6+)], end-of-data i32.
    """

    def __init__(self, version: Version) -> None:
        v = tuple(version[:2])
        self.version = version
        self.byte_counts = v >= (4, 1)
        self.rb_markers = v < (3, 0)
        self.rb_marker_ids = v >= (2, 0) and v < (3, 0)
        self.rb_error = v >= (2, 0)
        self.rb_params = v >= (2, 6)
        self.skeletons = v >= (2, 1)
        self.assets = v >= (4, 1)
        self.labeled = v >= (2, 3)
        self.lm_params = v >= (2, 6)
        self.lm_residual = v >= (3, 0)
        self.force_plates = v >= (2, 9)
        self.devices = v >= (2, 11)
        self.latency = v < (3, 0)
        self.ticks = v >= (3, 0)
        self.precision = v >= (4, 1)
        self.frame_params = v >= (2, 6)
        self.timestamp = "" if v < (2, 6) else ("f" if v < (2, 7) else "d")
        self.lm_struct = struct.Struct(
            "<i3ff" + ("h" if self.lm_params else "") + ("f" if self.lm_residual else "")
        )
        self.lm_size = self.lm_struct.size
        self.suffix = struct.Struct(self._suffix_format())
        #: 3.0-4.0: the force-plate and device counts with the suffix, read at once
        #: when both sections are empty (the usual case).
        self.tail = struct.Struct("<ii" + self.suffix.format[1:]) \
            if self.ticks and not self.byte_counts else None
        #: 4.1+: (name, item size, fixed size?) of each section in wire order (the
        #: rigid bodies third); a variable section needs at least ``item size`` B per item.
        self.counted_sections = (
            ("marker set", 5, False), ("other marker", 12, True),
            ("rigid body", RIGID_BODY.size, True), ("skeleton", 8, False),
            ("asset", 12, False), ("labeled marker", self.lm_struct.size, True),
            ("force plate", 8, False), ("device", 8, False),
        )

    def _suffix_format(self) -> str:
        fmt = "<" + ("f" if self.latency else "") + "II" + self.timestamp
        fmt += ("QQQ" if self.ticks else "") + ("II" if self.precision else "")
        return fmt + ("h" if self.frame_params else "") + "i"

    def split_suffix(self, values: tuple) -> tuple:
        """Suffix values -> (latency, timecode, subframe, timestamp, mid, received,
        transmit, precision s, precision fraction, params, end tag), None if absent."""
        it = iter(values)
        latency = next(it) if self.latency else None
        timecode, subframe = next(it), next(it)
        timestamp = next(it) if self.timestamp else None
        mid, rcv, tx = (next(it), next(it), next(it)) if self.ticks else (None, None, None)
        ps, pf = (next(it), next(it)) if self.precision else (None, None)
        params = next(it) & 0xFFFF if self.frame_params else None
        return latency, timecode, subframe, timestamp, mid, rcv, tx, ps, pf, params, next(it)


BODY_RUNS: dict[int, struct.Struct] = {}


def body_run(n: int) -> struct.Struct:
    """The struct of ``n`` consecutive 3.0+ rigid bodies, one read for the whole run.

    Cached per count: a stream keeps the same number of bodies frame after frame.
    """
    run = BODY_RUNS.get(n)
    if run is None:
        if len(BODY_RUNS) >= 64:  # bounded, whatever counts a stream shows
            BODY_RUNS.clear()
        run = BODY_RUNS[n] = struct.Struct("<" + RIGID_BODY.format[1:] * n)
    return run


@lru_cache(maxsize=32)
def _layout(major: int, minor: int) -> Layout:
    return Layout(Version(major, minor))


def layout_for(version: tuple[int, ...]) -> Layout:
    """The cached layout of ``version`` (only major and minor matter).

    :raises DecodeError: wrong_version, if the version has no known layout.
    """
    if len(version) < 2 or not supported(tuple(version)):
        raise DecodeError("wrong_version", f"NatNet {version} is not supported")
    return _layout(int(version[0]), int(version[1]))


def check_count(n: int, off: int, end: int, min_size: int, what: str) -> None:
    """Reject a negative count, or one whose items cannot fit in ``end - off`` bytes.

    This keeps every allocation bounded by the datagram's size.
    """
    if n < 0:
        raise DecodeError("garbage", f"negative {what} count {n}")
    if n * min_size > end - off:
        raise DecodeError("truncated", f"{n} {what} need {n * min_size} B, {end - off} left")


def check_bytes(nbytes: int, off: int, end: int, what: str) -> None:
    """Reject a 4.1+ section byte count that is negative or runs past ``end``."""
    if nbytes < 0:
        raise DecodeError("garbage", f"negative {what} byte count {nbytes}")
    if nbytes > end - off:
        raise DecodeError("truncated", f"{what}: {nbytes} B, {end - off} left")


def cstring_end(data: bytes, off: int, end: int) -> int:
    """Offset of the NUL ending the string at ``off``.

    :raises DecodeError: truncated, if no NUL before ``end``.
    """
    z = data.find(b"\0", off, end)
    if z < 0:
        raise DecodeError("truncated", f"unterminated string at offset {off}")
    return z


def read_cstring(data: bytes, off: int, end: int) -> tuple[str, int]:
    """(string, offset after its NUL); undecodable bytes become U+FFFD."""
    z = cstring_end(data, off, end)
    return data[off:z].decode("utf-8", "replace"), z + 1
