"""Rigid bodies in frames of data (natnet.md §3.3), shared by the frame decoder
and the on-demand section decoders (skeleton bones are rigid bodies too)."""

from __future__ import annotations

import struct
from itertools import repeat
from typing import NamedTuple

from fleetctl_adapters.natnet.layout import (
    F32,
    I32,
    RIGID_BODY_HEAD,
    XYZ,
    Layout,
    check_count,
)


class RigidBodyMarker(NamedTuple):
    """A per-body marker, sent inside the rigid body only before NatNet 3.0."""

    position: tuple[float, float, float]  # m, Motive world frame
    id: int | None
    size: float | None  # m


class RigidBody(NamedTuple):
    """One rigid body as Motive streams it (natnet.md §3.3).

    position: m, Motive world frame. orientation: (qx, qy, qz, qw).
    mean_error: mean marker error in m (None before NatNet 2.0).
    params: the int16 params as unsigned bits (None before 2.6).
    markers: the 2.x per-body marker list (None from 3.0 on).
    """

    id: int
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    mean_error: float | None
    params: int | None
    markers: tuple[RigidBodyMarker, ...] | None = None

    @property
    def tracking_valid(self) -> bool:
        """Params bit 0. Before 2.6 there is no flag: a zero mean error means lost
        (2.0 to 2.5), and before 2.0 nothing says so (always True)."""
        if self.params is None:
            return self.mean_error is None or self.mean_error != 0.0
        return bool(self.params & 0x01)


#: The values of one 3.0+ rigid body in a frame's flat run (layout.RIGID_BODY).
BODY_VALUES = 10


def group_bodies(values: tuple) -> tuple[RigidBody, ...]:
    """A flat run of 3.0+ body values -> one RigidBody per body.

    The grouping runs in C (slices, zip, map): a Python loop per body costs more
    than reading the bytes did.
    """
    v = values
    if len(v) == BODY_VALUES:  # one body: the zips would cost more than they save
        return (tuple.__new__(RigidBody, (v[0], v[1:4], v[4:8], v[8], v[9], None)),)
    n = len(v) // BODY_VALUES
    return tuple(map(tuple.__new__, repeat(RigidBody, n), zip(
        v[0::10], zip(v[1::10], v[2::10], v[3::10]), zip(v[4::10], v[5::10], v[6::10], v[7::10]),
        v[8::10], v[9::10], repeat(None, n))))


def read_rigid_body_2x(d: bytes, off: int, end: int, lay: Layout) -> tuple[RigidBody, int]:
    """A pre-3.0 rigid body with its per-body marker list; (body, next offset)."""
    t = RIGID_BODY_HEAD.unpack_from(d, off)
    (n,) = I32.unpack_from(d, off + 32)
    off += 36
    per = 20 if lay.rb_marker_ids else 12
    check_count(n, off, end, per, "rigid-body marker")
    positions = [XYZ.unpack_from(d, off + 12 * i) for i in range(n)]
    off += 12 * n
    ids: tuple = (None,) * n
    sizes: tuple = (None,) * n
    if lay.rb_marker_ids:
        ids = struct.unpack_from(f"<{n}i", d, off)
        sizes = struct.unpack_from(f"<{n}f", d, off + 4 * n)
        off += 8 * n
    error = params = None
    if lay.rb_error:
        (error,) = F32.unpack_from(d, off)
        off += 4
    if lay.rb_params:
        params = struct.unpack_from("<H", d, off)[0]
        off += 2
    markers = tuple(RigidBodyMarker(p, i, s) for p, i, s in zip(positions, ids, sizes))
    return RigidBody(t[0], t[1:4], t[4:8], error, params, markers), off
