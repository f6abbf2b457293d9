"""Decode NAT_FRAMEOFDATA (natnet.md §3) for NatNet 2.0 through 4.x.

The walk reads only what a pose source needs (frame number, rigid bodies,
suffix) and walks every other section just far enough to skip it, remembering
where its count is. Those sections are decoded on demand from the kept datagram
(the ``FrameOfData`` properties, :mod:`.sections`). Reads are few and wide, as
each call costs more than the bytes it reads: the header with the first counts,
a 3.0+ run of rigid bodies, and (3.0-4.0) empty force plates and devices with
the suffix are one read each.

Every read is bounds-checked against the datagram: a count is checked against
the bytes left before its items are touched, and the walk must end exactly at
the end of the payload on a zero end-of-data tag.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from fleetctl_adapters.natnet import sections as _sections
from fleetctl_adapters.natnet.bodies import RigidBody, group_bodies, read_rigid_body_2x
from fleetctl_adapters.natnet.layout import (
    BODY_RUNS,
    HEAD,
    I32,
    I32X2,
    Layout,
    body_run,
    check_bytes,
    check_count,
    cstring_end,
    layout_for,
)
from fleetctl_adapters.natnet.protocol import DecodeError, Version, split_header

_new = tuple.__new__


class FrameOfData(NamedTuple):
    """A decoded NAT_FRAMEOFDATA. Fields a version does not carry are None.

    body_values: the rigid bodies as read: from 3.0 on one flat run of
    (id, x, y, z, qx, qy, qz, qw, mean error, params) per body, grouped into
    RigidBody objects only when ``rigid_bodies`` is read; before 3.0 the
    RigidBody objects themselves (each carries its own marker list).
    timestamp: s since Motive started (2.6+). The three ``*_ticks`` are uint64
    ticks of the server's clock (3.0+; divide by the server-info frequency).
    precision_seconds/fraction: the 4.1+ external-clock timestamp (0 if absent).
    software_latency: the 2.x "latency" float (untrustworthy; natnet.md §3.2).
    raw, sections: the datagram and, per skipped section, the offset of its
    count (None if the version has no such section), for the on-demand properties.
    """

    frame_number: int
    body_values: tuple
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
    sections: tuple[int | None, ...]

    @property
    def rigid_bodies(self) -> tuple[RigidBody, ...]:
        if self.version[0] < 3:
            return self.body_values
        return group_bodies(self.body_values)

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
        return _sections.analog(self.raw, self.sections[5], layout_for(self.version), "force plate")

    @property
    def devices(self) -> tuple[_sections.AnalogData, ...]:
        return _sections.analog(self.raw, self.sections[6], layout_for(self.version), "device")

    @property
    def section_bytes(self) -> dict[str, int] | None:
        """The 4.1+ byte count of every section but the rigid bodies (None before 4.1)."""
        if self.version < (4, 1):
            return None
        names, raw = _sections.SECTION_NAMES, self.raw
        return {n: I32.unpack_from(raw, at + 4)[0] for n, at in zip(names, self.sections, strict=True)}


def decode_frame(datagram: bytes, version: tuple[int, ...] | Layout) -> FrameOfData:
    """Decode one whole NAT_FRAMEOFDATA datagram (header included).

    :param version: the server's NatNet version, e.g. ``(3, 0)`` or a Version.
    :raises DecodeError: on any datagram that does not fit the layout exactly.
    """
    lay = version if isinstance(version, Layout) else layout_for(version)
    if type(datagram) is not bytes:
        datagram = bytes(datagram)
    end = len(datagram)
    if end < 16:
        _reject_short(datagram, lay)
    msg_id, size, frame_number, n, k = HEAD.unpack_from(datagram)
    if msg_id != 7 or size != end - 4:
        msg_id, _ = split_header(datagram)  # raises the precise error
        raise DecodeError("garbage", f"message id {msg_id} is not a frame of data")
    try:
        if lay.byte_counts:
            return _decode_counted(datagram, lay, frame_number)
        return _decode_plain(datagram, lay, frame_number, n, k)
    except struct.error as exc:  # a fixed-size read ran past the end
        raise DecodeError("truncated", str(exc)) from None


def _reject_short(d: bytes, lay: Layout) -> None:
    """A datagram too short for a header, the frame number and two counts: the
    header's error if it has one, else what the first count makes of it."""
    msg_id, _ = split_header(d)
    if msg_id != 7:
        raise DecodeError("garbage", f"message id {msg_id} is not a frame of data")
    if not lay.byte_counts and len(d) >= 12 and I32.unpack_from(d, 8)[0] < 0:
        raise DecodeError("garbage", f"negative marker set count {I32.unpack_from(d, 8)[0]}")
    raise DecodeError("truncated", f"{len(d)} bytes: no room for the frame's first counts")


def _decode_plain(d: bytes, lay: Layout, frame_number: int, n: int, k: int) -> FrameOfData:
    """Before 4.1: no byte counts, so every section is walked.

    ``n`` is the marker-set count and ``k`` the other-marker count if there are
    no marker sets. Empty sections (the usual case) skip the helper calls;
    every count is checked against the bytes left before it is used.
    """
    end = len(d)
    if n:
        off = _skip_marker_sets(d, 12, end, n)
        (k,) = I32.unpack_from(d, off)
        off += 4
    else:
        off = 16
    om = off - 4
    if k < 0 or 12 * k > end - off:
        check_count(k, off, end, 12, "other marker")
    off += 12 * k
    (n,) = I32.unpack_from(d, off)
    off += 4
    if lay.rb_markers:
        bodies, off = _read_bodies_2x(d, off, end, n, lay)
    else:  # 3.0+: the whole run of bodies in one read
        if n < 0 or 38 * n > end - off:
            check_count(n, off, end, 38, "rigid body")
        bodies = (BODY_RUNS.get(n) or body_run(n)).unpack_from(d, off)
        off += 38 * n
    sk = lm = None
    if lay.skeletons:
        sk = off
        (n,) = I32.unpack_from(d, off)
        off = _skip_skeletons(d, off + 4, end, n, lay) if n else off + 4
    if lay.labeled:
        lm = off
        (n,) = I32.unpack_from(d, off)
        off += 4
        size = lay.lm_size
        if n < 0 or size * n > end - off:
            check_count(n, off, end, size, "labeled marker")
        off += size * n
    tail = lay.tail
    if tail is not None and end - off == tail.size:
        nf, nd, tc, sub, ts, mid, rcv, tx, params, tag = tail.unpack_from(d, off)
        if not (nf or nd or tag):  # no force plates, no devices, a zero end tag
            # as _finish builds it, without the call
            return _new(FrameOfData, (frame_number, bodies, tc, sub, ts, mid, rcv, tx, None, None,
                                      params & 0xFFFF, None, lay.version, d,
                                      (8, om, sk, None, lm, off, off + 4)))
    return _decode_analog_and_suffix(d, off, lay, frame_number, bodies, (8, om, sk, None, lm))


def _decode_analog_and_suffix(
    d: bytes, off: int, lay: Layout, frame_number: int, bodies: tuple, spans: tuple,
) -> FrameOfData:
    """The force plates and devices of a pre-4.1 frame, then its suffix."""
    end = len(d)
    fp = dv = None
    if lay.force_plates:
        (n,) = I32.unpack_from(d, off)
        fp = off
        off = _skip_analog(d, off + 4, end, n) if n else off + 4
    if lay.devices:
        (n,) = I32.unpack_from(d, off)
        dv = off
        off = _skip_analog(d, off + 4, end, n) if n else off + 4
    values = lay.suffix.unpack_from(d, off)
    _check_end(d, off, lay)
    return _finish(lay, frame_number, bodies, values, d, (*spans, fp, dv))


def _decode_counted(d: bytes, lay: Layout, frame_number: int) -> FrameOfData:
    """4.1+: each section count is followed by its body's byte count.

    Fixed-size sections must fill their byte count exactly; the others are
    skipped by it (the on-demand decoders check them when asked).
    """
    end = len(d)
    off = 8
    spans: list[int] = []
    for what, size, fixed in lay.counted_sections:
        n, nb = I32X2.unpack_from(d, off)
        if (n or nb) and (n < 0 or nb < 0 or nb > end - off - 8
                          or (nb != n * size if fixed else n * size > nb)):
            _reject(n, nb, off + 8, end, size, what, fixed)
        spans.append(off)
        off += 8 + nb
    rb = spans.pop(2)  # the rigid bodies are read now, the other sections on demand
    bodies = body_run(I32.unpack_from(d, rb)[0]).unpack_from(d, rb + 8)
    values = lay.suffix.unpack_from(d, off)
    _check_end(d, off, lay)
    return _finish(lay, frame_number, bodies, values, d, tuple(spans))


def _reject(n: int, nb: int, off: int, end: int, size: int, what: str, fixed: bool) -> None:
    """Raise the precise error for a bad 4.1+ (count, byte count) pair."""
    if n < 0:
        raise DecodeError("garbage", f"negative {what} count {n}")
    check_bytes(nb, off, end, what)
    if fixed:
        raise DecodeError("wrong_version", f"{n} {what}s in {nb} B, expected {n * size}")
    raise DecodeError("garbage", f"{n} {what}s cannot fit in {nb} B")


def _read_bodies_2x(d: bytes, off: int, end: int, n: int, lay: Layout) -> tuple[tuple, int]:
    """(the frame's RigidBody objects, offset after them) before 3.0."""
    check_count(n, off, end, 36, "rigid body")
    out = []
    for _ in range(n):
        body, off = read_rigid_body_2x(d, off, end, lay)
        out.append(body)
    return tuple(out), off


def _skip_marker_sets(d: bytes, off: int, end: int, n: int) -> int:
    if n < 0 or 5 * n > end - off:  # at least a NUL and a count each
        check_count(n, off, end, 5, "marker set")
    unpack = I32.unpack_from
    for _ in range(n):
        z = d.find(b"\0", off, end)
        if z < 0:
            cstring_end(d, off, end)  # raises the precise error
        (k,) = unpack(d, z + 1)
        off = z + 5 + 12 * k
        if k < 0 or off > end:
            check_count(k, z + 5, end, 12, "marker-set marker")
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


def _check_end(d: bytes, off: int, lay: Layout) -> None:
    """The payload must end exactly after the suffix."""
    left = len(d) - off - lay.suffix.size
    if left:
        raise DecodeError("wrong_version", f"{left} bytes left after the suffix")


def _finish(
    lay: Layout, frame_number: int, bodies: tuple, values: tuple, d: bytes,
    spans: tuple[int | None, ...],
) -> FrameOfData:
    """The frame, from its suffix values; the end-of-data tag must be zero."""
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
