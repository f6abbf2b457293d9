"""On-demand decoders for the frame sections a pose source does not need
(natnet.md §3.2): marker sets, other markers, skeletons, assets, labeled
markers, force plates and devices.

Each takes the datagram, the offset of the section's count recorded by the
frame walk (None if the version has no such section) and the layout. In 4.1+
a section must consume exactly its byte count.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable
from typing import NamedTuple, TypeVar

from fleetctl_adapters.natnet.bodies import RigidBody, read_rigid_body_2x
from fleetctl_adapters.natnet.layout import (
    ASSET_BODY,
    ASSET_MARKER,
    I32,
    I32X2,
    RIGID_BODY,
    XYZ,
    Layout,
    check_count,
    read_cstring,
)
from fleetctl_adapters.natnet.protocol import DecodeError

SECTION_NAMES = (
    "marker_sets", "other_markers", "skeletons", "assets",
    "labeled_markers", "force_plates", "devices",
)

Vec3 = tuple[float, float, float]
Span = tuple[int, int, int, int]
_F = TypeVar("_F", bound=Callable)


def _guarded(fn: _F) -> _F:
    """A fixed-size read past the datagram is a truncated packet, not a crash."""

    @functools.wraps(fn)
    def wrapper(*args):
        try:
            return fn(*args)
        except struct.error as exc:
            raise DecodeError("truncated", f"{fn.__name__}: {exc}") from None

    return wrapper  # type: ignore[return-value]


class MarkerSet(NamedTuple):
    name: str
    positions: tuple[Vec3, ...]  # m, Motive world frame


class Skeleton(NamedTuple):
    id: int
    bones: tuple[RigidBody, ...]  # bone ids are skeleton_id << 16 | bone_id


class LabeledMarker(NamedTuple):
    """id: (model_id << 16) | member_id for asset markers; size, residual in m."""

    id: int
    position: Vec3
    size: float
    params: int | None
    residual: float | None

    @property
    def model_id(self) -> int:
        return self.id >> 16

    @property
    def marker_id(self) -> int:
        return self.id & 0xFFFF

    @property
    def occluded(self) -> bool:
        return bool((self.params or 0) & 0x01)


class AssetBody(NamedTuple):
    id: int
    position: Vec3
    orientation: tuple[float, float, float, float]
    mean_error: float
    params: int


class AssetMarker(NamedTuple):
    id: int
    position: Vec3
    size: float
    params: int
    residual: float


class Asset(NamedTuple):
    id: int
    rigid_bodies: tuple[AssetBody, ...]
    markers: tuple[AssetMarker, ...]


class AnalogData(NamedTuple):
    """A force plate or device: per channel, the values of each sub-frame."""

    id: int
    channels: tuple[tuple[float, ...], ...]


def _span(raw: bytes, at: int, lay: Layout) -> Span:
    """(first item, item count, end, byte count or -1) of the section counted at ``at``.

    The end is the 4.1+ byte count's limit if there is one, else the datagram's.
    """
    if lay.byte_counts:
        n, nbytes = I32X2.unpack_from(raw, at)
        return at + 8, n, at + 8 + nbytes, nbytes
    (n,) = I32.unpack_from(raw, at)
    return at + 4, n, len(raw), -1


def _done(off: int, span: Span, what: str) -> None:
    """In 4.1+, the decoded items must use exactly the section's byte count."""
    start, _, _, nbytes = span
    if nbytes >= 0 and off - start != nbytes:
        raise DecodeError("wrong_version", f"{what}: used {off - start} B of {nbytes}")


def _xyz_list(raw: bytes, off: int, end: int, n: int, what: str) -> tuple[tuple[Vec3, ...], int]:
    check_count(n, off, end, 12, what)
    return tuple(XYZ.iter_unpack(memoryview(raw)[off:off + 12 * n])), off + 12 * n


@_guarded
def marker_sets(raw: bytes, at: int | None, lay: Layout) -> tuple[MarkerSet, ...]:
    if at is None:
        return ()
    span = off, n, end, _ = _span(raw, at, lay)
    check_count(n, off, end, 5, "marker set")
    out = []
    for _ in range(n):
        name, off = read_cstring(raw, off, end)
        (k,) = I32.unpack_from(raw, off)
        positions, off = _xyz_list(raw, off + 4, end, k, "marker-set marker")
        out.append(MarkerSet(name, positions))
    _done(off, span, "marker sets")
    return tuple(out)


@_guarded
def other_markers(raw: bytes, at: int | None, lay: Layout) -> tuple[Vec3, ...]:
    if at is None:
        return ()
    span = off, n, end, _ = _span(raw, at, lay)
    positions, off = _xyz_list(raw, off, end, n, "other marker")
    _done(off, span, "other markers")
    return positions


@_guarded
def skeletons(raw: bytes, at: int | None, lay: Layout) -> tuple[Skeleton, ...]:
    if at is None:
        return ()
    span = off, count, end, _ = _span(raw, at, lay)
    check_count(count, off, end, 8, "skeleton")
    out = []
    for _ in range(count):
        sid, n = I32X2.unpack_from(raw, off)
        off += 8
        bones = []
        check_count(n, off, end, 36 if lay.rb_markers else 38, "bone")
        for _ in range(n):
            if lay.rb_markers:
                bone, off = read_rigid_body_2x(raw, off, end, lay)
            else:
                t = RIGID_BODY.unpack_from(raw, off)
                bone = RigidBody(t[0], t[1:4], t[4:8], t[8], t[9] & 0xFFFF)
                off += 38
            bones.append(bone)
        out.append(Skeleton(sid, tuple(bones)))
    _done(off, span, "skeletons")
    return tuple(out)


@_guarded
def assets(raw: bytes, at: int | None, lay: Layout) -> tuple[Asset, ...]:
    if at is None:
        return ()
    span = off, count, end, _ = _span(raw, at, lay)
    check_count(count, off, end, 12, "asset")
    out = []
    for _ in range(count):
        aid, n = I32X2.unpack_from(raw, off)
        off += 8
        check_count(n, off, end, 38, "asset rigid body")
        bodies = tuple(
            AssetBody(t[0], t[1:4], t[4:8], t[8], t[9] & 0xFFFF)
            for t in ASSET_BODY.iter_unpack(memoryview(raw)[off:off + 38 * n])
        )
        off += 38 * n
        (m,) = I32.unpack_from(raw, off)
        off += 4
        check_count(m, off, end, 26, "asset marker")
        markers = tuple(
            AssetMarker(t[0], t[1:4], t[4], t[5] & 0xFFFF, t[6])
            for t in ASSET_MARKER.iter_unpack(memoryview(raw)[off:off + 26 * m])
        )
        off += 26 * m
        out.append(Asset(aid, bodies, markers))
    _done(off, span, "assets")
    return tuple(out)


@_guarded
def labeled_markers(raw: bytes, at: int | None, lay: Layout) -> tuple[LabeledMarker, ...]:
    if at is None:
        return ()
    span = off, n, end, _ = _span(raw, at, lay)
    size = lay.lm_size
    check_count(n, off, end, size, "labeled marker")
    out = []
    for t in lay.lm_struct.iter_unpack(memoryview(raw)[off:off + size * n]):
        params = t[5] & 0xFFFF if lay.lm_params else None
        residual = t[-1] if lay.lm_residual else None
        out.append(LabeledMarker(t[0], t[1:4], t[4], params, residual))
    _done(off + size * n, span, "labeled markers")
    return tuple(out)


@_guarded
def analog(raw: bytes, at: int | None, lay: Layout, what: str) -> tuple[AnalogData, ...]:
    """Force plates or devices (the same structure; float32 values)."""
    if at is None:
        return ()
    span = off, count, end, _ = _span(raw, at, lay)
    check_count(count, off, end, 8, what)
    out = []
    for _ in range(count):
        did, channels = I32X2.unpack_from(raw, off)
        off += 8
        check_count(channels, off, end, 4, "channel")
        values = []
        for _ in range(channels):
            (k,) = I32.unpack_from(raw, off)
            check_count(k, off + 4, end, 4, "channel value")
            values.append(struct.unpack_from(f"<{k}f", raw, off + 4))
            off += 4 + 4 * k
        out.append(AnalogData(did, tuple(values)))
    _done(off, span, what + "s")
    return tuple(out)
