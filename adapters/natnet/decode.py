"""Decode NAT_FRAMEOFDATA (natnet.md §3) for NatNet 2.0 through 4.x.

The fast path reads only what a pose source needs (frame number, rigid bodies,
suffix) and walks every other section just far enough to skip it, remembering
where it starts. Those sections are decoded on demand from the kept datagram
(the ``FrameOfData`` properties, :mod:`.sections`).

Every read is bounds-checked against the datagram: a count is checked against
the bytes left before its items are touched, and the walk must end exactly at
the end of the payload on a zero end-of-data tag.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from fleetctl_adapters.natnet import sections as _sections
from fleetctl_adapters.natnet.bodies import RigidBody, read_rigid_body_2x
from fleetctl_adapters.natnet.layout import (
    I32,
    I32X2,
    RIGID_BODY,
    Layout,
    check_bytes,
    check_count,
    cstring_end,
    layout_for,
)
from fleetctl_adapters.natnet.protocol import HEADER, DecodeError, Version, split_header

Span = tuple[int, int, int]  # (offset of the first item, item count, byte count or -1)
_new = tuple.__new__


class FrameOfData(NamedTuple):
    """A decoded NAT_FRAMEOFDATA. Fields a version does not carry are None.

    timestamp: s since Motive started (2.6+). The three ``*_ticks`` are uint64
    ticks of the server's clock (3.0+; divide by the server-info frequency).
    precision_seconds/fraction: the 4.1+ external-clock timestamp (0 if absent).
    software_latency: the 2.x "latency" float (untrustworthy; natnet.md §3.2).
    raw, sections: the datagram and where each skipped section starts, for
    the on-demand properties.
    """

    frame_number: int
    rigid_bodies: tuple[RigidBody, ...]
    timecode: int
    timecode_subframe: int
    timestamp: float | None
    mid_exposure_ticks: int | None
    data_received_ticks: int | None
    transmit_ticks: int | None
    precision_seconds: int | None
    precision_fraction: int | None
    params: int | None
    software_latency: float | None
    version: Version
    raw: bytes
    sections: tuple[Span | None, ...]

    @property
    def size(self) -> int:
        """Bytes consumed: the whole datagram, header included."""
        return len(self.raw)

    @property
    def is_recording(self) -> bool:
        return bool((self.params or 0) & 0x01)

    @property
    def tracked_models_changed(self) -> bool:
        """Frame params bit 0x02: the model definitions should be fetched again."""
        return bool((self.params or 0) & 0x02)

    @property
    def edit_mode(self) -> bool:
        """Frame params bit 0x04 (NatNetTypes 4.3): playback, frame numbers may loop."""
        return bool((self.params or 0) & 0x04)

    @property
    def marker_sets(self) -> tuple[_sections.MarkerSet, ...]:
        return _sections.marker_sets(self.raw, self.sections[0], layout_for(self.version))

    @property
    def other_markers(self) -> tuple[tuple[float, float, float], ...]:
        return _sections.other_markers(self.raw, self.sections[1], layout_for(self.version))

    @property
    def skeletons(self) -> tuple[_sections.Skeleton, ...]:
        return _sections.skeletons(self.raw, self.sections[2], layout_for(self.version))

    @property
    def assets(self) -> tuple[_sections.Asset, ...]:
        return _sections.assets(self.raw, self.sections[3], layout_for(self.version))

    @property
    def labeled_markers(self) -> tuple[_sections.LabeledMarker, ...]:
        return _sections.labeled_markers(self.raw, self.sections[4], layout_for(self.version))

    @property
    def force_plates(self) -> tuple[_sections.AnalogData, ...]:
        return _sections.analog(self.raw, self.sections[5], "force plate")

    @property
    def devices(self) -> tuple[_sections.AnalogData, ...]:
        return _sections.analog(self.raw, self.sections[6], "device")

    @property
    def section_bytes(self) -> dict[str, int] | None:
        """The 4.1+ byte count of every section but the rigid bodies (None before 4.1)."""
        if self.sections[0] is None or self.sections[0][2] < 0:
            return None
        names = _sections.SECTION_NAMES
        return {n: s[2] for n, s in zip(names, self.sections, strict=True) if s is not None}


def decode_frame(datagram: bytes, version: tuple[int, ...] | Layout) -> FrameOfData:
    """Decode one whole NAT_FRAMEOFDATA datagram (header included).

    :param version: the server's NatNet version, e.g. ``(3, 0)`` or a Version.
    :raises DecodeError: on any datagram that does not fit the layout exactly.
    """
    lay = version if isinstance(version, Layout) else layout_for(version)
    if type(datagram) is not bytes:
        datagram = bytes(datagram)
    if len(datagram) < 4 or datagram[0] != 7 or datagram[1] != 0 or \
            len(datagram) != 4 + HEADER.unpack_from(datagram)[1]:
        msg_id, _ = split_header(datagram)  # raises the precise error
        raise DecodeError("garbage", f"message id {msg_id} is not a frame of data")
    try:
        if lay.byte_counts:
            return _decode_counted(datagram, lay)
        return _decode_plain(datagram, lay)
    except struct.error as exc:  # a fixed-size read ran past the end
        raise DecodeError("truncated", str(exc)) from None


def _decode_plain(d: bytes, lay: Layout) -> FrameOfData:
    """Before 4.1: no byte counts, so every section is walked.

    Empty sections (the usual case) skip the helper calls; every count is still
    checked against the bytes left before it is used.
    """
    end = len(d)
    frame_number, n = I32X2.unpack_from(d, 4)
    ms = (12, n, -1)
    off = _skip_marker_sets(d, 12, end, n) if n else 12
    (n,) = I32.unpack_from(d, off)
    off += 4
    if n < 0 or 12 * n > end - off:
        check_count(n, off, end, 12, "other marker")
    om = (off, n, -1)
    off += 12 * n
    (n,) = I32.unpack_from(d, off)
    bodies, off = _read_bodies(d, off + 4, end, n, lay)
    sk = lm = fp = dv = None
    if lay.skeletons:
        (n,) = I32.unpack_from(d, off)
        sk = (off + 4, n, -1)
        off = _skip_skeletons(d, off + 4, end, n, lay) if n else off + 4
    if lay.labeled:
        (n,) = I32.unpack_from(d, off)
        off += 4
        size = lay.lm_struct.size
        if n < 0 or size * n > end - off:
            check_count(n, off, end, size, "labeled marker")
        lm = (off, n, -1)
        off += size * n
    if lay.force_plates:
        (n,) = I32.unpack_from(d, off)
        fp = (off + 4, n, -1)
        off = _skip_analog(d, off + 4, end, n) if n else off + 4
    if lay.devices:
        (n,) = I32.unpack_from(d, off)
        dv = (off + 4, n, -1)
        off = _skip_analog(d, off + 4, end, n) if n else off + 4
    return _finish(d, off, lay, frame_number, bodies, (ms, om, sk, None, lm, fp, dv))


def _decode_counted(d: bytes, lay: Layout) -> FrameOfData:
    """4.1+: each section count is followed by its body's byte count.

    Fixed-size sections must fill their byte count exactly; the others are
    skipped by it (the on-demand decoders check them when asked).
    """
    end = len(d)
    (frame_number,) = I32.unpack_from(d, 4)
    off = 8
    spans: list[Span] = []
    bodies: tuple[RigidBody, ...] = ()
    for what, size, fixed in lay.counted_sections:
        n, nb = I32X2.unpack_from(d, off)
        off += 8
        if n < 0 or nb < 0 or nb > end - off or (nb != n * size if fixed else n * size > nb):
            _reject(n, nb, off, end, size, what, fixed)
        if what == "rigid body":
            bodies = _read_bodies(d, off, end, n, lay)[0]
        else:
            spans.append((off, n, nb))
        off += nb
    return _finish(d, off, lay, frame_number, bodies, tuple(spans))


def _reject(n: int, nb: int, off: int, end: int, size: int, what: str, fixed: bool) -> None:
    """Raise the precise error for a bad 4.1+ (count, byte count) pair."""
    if n < 0:
        raise DecodeError("garbage", f"negative {what} count {n}")
    check_bytes(nb, off, end, what)
    if fixed:
        raise DecodeError("wrong_version", f"{n} {what}s in {nb} B, expected {n * size}")
    raise DecodeError("garbage", f"{n} {what}s cannot fit in {nb} B")


def _read_bodies(
    d: bytes, off: int, end: int, n: int, lay: Layout
) -> tuple[tuple[RigidBody, ...], int]:
    """(rigid bodies, offset after them)."""
    if not lay.rb_markers:
        if n < 0 or 38 * n > end - off:
            check_count(n, off, end, 38, "rigid body")
        if n == 1:  # the common lab case, without the slice
            i, x, y, z, qx, qy, qz, qw, e, p = RIGID_BODY.unpack_from(d, off)
            return (_new(RigidBody, (i, (x, y, z), (qx, qy, qz, qw), e, p, None)),), off + 38
        stop = off + 38 * n
        # tuple.__new__ skips the NamedTuple's Python-level __new__: a third faster per body
        bodies = tuple([_new(RigidBody, (i, (x, y, z), (qx, qy, qz, qw), e, p, None))
                        for i, x, y, z, qx, qy, qz, qw, e, p
                        in RIGID_BODY.iter_unpack(memoryview(d)[off:stop])])
        return bodies, stop
    check_count(n, off, end, 36, "rigid body")
    out = []
    for _ in range(n):
        body, off = read_rigid_body_2x(d, off, end, lay)
        out.append(body)
    return tuple(out), off


def _skip_marker_sets(d: bytes, off: int, end: int, n: int) -> int:
    check_count(n, off, end, 5, "marker set")  # at least a NUL and a count each
    find, unpack = d.find, I32.unpack_from
    for _ in range(n):
        z = find(b"\0", off, end)
        if z < 0:
            cstring_end(d, off, end)  # raises the precise error
        (k,) = unpack(d, z + 1)
        off = z + 5
        if k < 0 or 12 * k > end - off:
            check_count(k, off, end, 12, "marker-set marker")
        off += 12 * k
    return off


def _skip_skeletons(d: bytes, off: int, end: int, n: int, lay: Layout) -> int:
    check_count(n, off, end, 8, "skeleton")
    for _ in range(n):
        _, bones = I32X2.unpack_from(d, off)
        off += 8
        if lay.rb_markers:
            check_count(bones, off, end, 36, "bone")
            for _ in range(bones):
                off = read_rigid_body_2x(d, off, end, lay)[1]
        else:
            check_count(bones, off, end, 38, "bone")
            off += 38 * bones
    return off


def _skip_analog(d: bytes, off: int, end: int, n: int) -> int:
    """Force plates and devices: id, channel count, per channel k × float32."""
    check_count(n, off, end, 8, "force plate or device")
    for _ in range(n):
        _, channels = I32X2.unpack_from(d, off)
        off += 8
        check_count(channels, off, end, 4, "channel")
        for _ in range(channels):
            (k,) = I32.unpack_from(d, off)
            off += 4
            check_count(k, off, end, 4, "channel value")
            off += 4 * k
    return off


def _finish(
    d: bytes, off: int, lay: Layout, frame_number: int,
    bodies: tuple[RigidBody, ...], spans: tuple[Span | None, ...],
) -> FrameOfData:
    """Read the suffix; the payload must end exactly after a zero end tag."""
    values = lay.suffix.unpack_from(d, off)
    left = len(d) - off - lay.suffix.size
    if left:
        raise DecodeError("wrong_version", f"{left} bytes left after the suffix")
    if lay.ticks:  # 3.0+, unpacked in place (the common cases)
        if lay.precision:
            tc, sub, ts, mid, rcv, tx, ps, pf, params, tag = values
        else:
            tc, sub, ts, mid, rcv, tx, params, tag = values
            ps = pf = None
        latency = None
        params &= 0xFFFF
    else:
        latency, tc, sub, ts, mid, rcv, tx, ps, pf, params, tag = lay.split_suffix(values)
    if tag != 0:
        raise DecodeError("wrong_version", f"end-of-data tag {tag}, expected 0")
    # tuple.__new__: the NamedTuple's Python-level __new__ costs a fifth of a small frame
    return _new(FrameOfData, (frame_number, bodies, tc, sub, ts, mid, rcv, tx, ps, pf, params,
                              latency, lay.version, d, spans))
