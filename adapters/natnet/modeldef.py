"""Decode NAT_MODELDEF, the data descriptions (natnet.md §4).

Rigid bodies are what the pose source needs (id -> name). The other dataset
types are decoded as far as the sheet documents them. Before 4.1 an unknown type
cannot be skipped (no byte count), so parsing stops there and what was read is
kept (``complete`` is False). In 4.1+ every dataset is skipped by its byte
count, even the types that are parsed, so a newer minor version cannot derail.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from fleetctl_adapters.natnet.layout import (
    I32,
    I32X2,
    I32X3,
    XYZ,
    check_bytes,
    check_count,
    layout_for,
    read_cstring,
)
from fleetctl_adapters.natnet.protocol import DecodeError, MessageId, split_header

_QUAT = struct.Struct("<4f")
_FORCE_PLATE_NUMBERS = struct.Struct("<2f3f144f12f")  # width, length, origin, cal., corners


class RigidBodyDescription(NamedTuple):
    """A rigid body (or skeleton bone) description.

    offset: m from the parent; rotation: qx qy qz qw (4.2+, else None).
    marker_offsets: m, body frame (3.0+); marker_labels: required active labels;
    marker_names: 4.0+.
    """

    name: str
    id: int
    parent_id: int
    offset: tuple[float, float, float]
    rotation: tuple[float, float, float, float] | None = None
    marker_offsets: tuple[tuple[float, float, float], ...] = ()
    marker_labels: tuple[int, ...] = ()
    marker_names: tuple[str, ...] = ()


class MarkerSetDescription(NamedTuple):
    name: str
    marker_names: tuple[str, ...]


class SkeletonDescription(NamedTuple):
    name: str
    id: int
    bones: tuple[RigidBodyDescription, ...]


class CameraDescription(NamedTuple):
    name: str
    position: tuple[float, float, float]  # m, Motive world frame
    orientation: tuple[float, float, float, float]


class AnalogDescription(NamedTuple):
    """A force plate (type 3) or device (type 4): id, name or serial, channel names."""

    id: int
    name: str
    serial: str
    channel_names: tuple[str, ...]


class AssetDescription(NamedTuple):
    name: str
    asset_type: int
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...]
    marker_names: tuple[str, ...]


class ModelDefinitions(NamedTuple):
    """Everything one NAT_MODELDEF described; ``complete`` is False when a dataset
    could not be read (the ones before it are kept)."""

    rigid_bodies: tuple[RigidBodyDescription, ...] = ()
    marker_sets: tuple[MarkerSetDescription, ...] = ()
    skeletons: tuple[SkeletonDescription, ...] = ()
    force_plates: tuple[AnalogDescription, ...] = ()
    devices: tuple[AnalogDescription, ...] = ()
    cameras: tuple[CameraDescription, ...] = ()
    assets: tuple[AssetDescription, ...] = ()
    complete: bool = True
    dataset_count: int = 0

    def names_by_id(self) -> dict[int, str]:
        """{streaming id: name} of the top-level rigid bodies (not bones)."""
        return {rb.id: rb.name for rb in self.rigid_bodies}


def decode_model_definitions(datagram: bytes, version: tuple[int, ...]) -> ModelDefinitions:
    """Decode one whole NAT_MODELDEF datagram for the server's NatNet ``version``.

    :raises DecodeError: truncated, garbage or wrong_version (see protocol).
    """
    layout_for(version)  # rejects unsupported versions
    v = tuple(version[:2])
    msg_id, _ = split_header(datagram)
    if msg_id != MessageId.MODELDEF:
        raise DecodeError("garbage", f"message id {msg_id} is not a model definition")
    data = bytes(datagram)
    try:
        return _datasets(data, v)
    except struct.error as exc:
        raise DecodeError("truncated", str(exc)) from None


def _datasets(d: bytes, v: tuple[int, int]) -> ModelDefinitions:
    end = len(d)
    (n,) = I32.unpack_from(d, 4)
    off = 8
    check_count(n, off, end, 8 if v >= (4, 1) else 4, "dataset")
    found: dict[str, list] = {k: [] for k in _FIELDS.values()}
    complete = True
    for _ in range(n):
        if v >= (4, 1):
            off, ok = _counted_dataset(d, off, end, v, found)
            complete &= ok
            continue
        (kind,) = I32.unpack_from(d, off)
        reader = _READERS.get(kind)
        if reader is None or v < _SINCE.get(kind, (0, 0)):
            complete = False  # cannot be skipped before 4.1: keep what was read
            break
        item, off = reader(d, off + 4, end, v)
        found[_FIELDS[kind]].append(item)
    else:
        if off != end:
            raise DecodeError("wrong_version", f"{end - off} bytes after the last dataset")
    return ModelDefinitions(**{k: tuple(x) for k, x in found.items()},
                            complete=complete, dataset_count=n)


def _counted_dataset(d: bytes, off: int, end: int, v: tuple[int, int],
                     found: dict[str, list]) -> tuple[int, bool]:
    """4.1+: (offset after the dataset, whether it was read)."""
    kind, nbytes = I32X2.unpack_from(d, off)
    off += 8
    check_bytes(nbytes, off, end, f"dataset type {kind}")
    stop = off + nbytes
    reader = _READERS.get(kind)
    if reader is None:
        return stop, True  # unknown to us, skipped cleanly
    try:
        item, used = reader(d, off, stop, v)
    except (DecodeError, struct.error):
        return stop, False
    if used > stop:
        return stop, False
    found[_FIELDS[kind]].append(item)
    return stop, True


def _rigid_body(d: bytes, off: int, end: int, v: tuple[int, int]) -> tuple[RigidBodyDescription, int]:
    name = ""
    if v >= (2, 0):
        name, off = read_cstring(d, off, end)
    rb_id, parent = I32X2.unpack_from(d, off)
    offset = XYZ.unpack_from(d, off + 8)
    off += 20
    rotation = None
    if v >= (4, 2):
        rotation = _QUAT.unpack_from(d, off)
        off += 16
    desc = RigidBodyDescription(name, rb_id, parent, offset, rotation)
    if v < (3, 0):
        return desc, off
    (n,) = I32.unpack_from(d, off)
    off += 4
    check_count(n, off, end, 16, "description marker")
    offsets = tuple(XYZ.iter_unpack(memoryview(d)[off:off + 12 * n]))
    off += 12 * n
    labels = struct.unpack_from(f"<{n}i", d, off)
    off += 4 * n
    names: list[str] = []
    if v >= (4, 0):
        for _ in range(n):
            marker_name, off = read_cstring(d, off, end)
            names.append(marker_name)
    return desc._replace(marker_offsets=offsets, marker_labels=labels,
                         marker_names=tuple(names)), off


def _names(d: bytes, off: int, end: int, n: int) -> tuple[tuple[str, ...], int]:
    check_count(n, off, end, 1, "name")
    names = []
    for _ in range(n):
        name, off = read_cstring(d, off, end)
        names.append(name)
    return tuple(names), off


def _marker_set(d: bytes, off: int, end: int, v: tuple[int, int]) -> tuple[MarkerSetDescription, int]:
    name, off = read_cstring(d, off, end)
    (n,) = I32.unpack_from(d, off)
    names, off = _names(d, off + 4, end, n)
    return MarkerSetDescription(name, names), off


def _skeleton(d: bytes, off: int, end: int, v: tuple[int, int]) -> tuple[SkeletonDescription, int]:
    name, off = read_cstring(d, off, end)
    sk_id, n = I32X2.unpack_from(d, off)
    off += 8
    check_count(n, off, end, 20, "bone")
    bones = []
    for _ in range(n):
        bone, off = _rigid_body(d, off, end, v)
        bones.append(bone)
    return SkeletonDescription(name, sk_id, tuple(bones)), off


def _force_plate(d: bytes, off: int, end: int, v: tuple[int, int]) -> tuple[AnalogDescription, int]:
    (fp_id,) = I32.unpack_from(d, off)
    serial, off = read_cstring(d, off + 4, end)
    off += _FORCE_PLATE_NUMBERS.size
    _, _, n = I32X3.unpack_from(d, off)  # plate type, channel data type, count
    names, off = _names(d, off + 12, end, n)
    return AnalogDescription(fp_id, "", serial, names), off


def _device(d: bytes, off: int, end: int, v: tuple[int, int]) -> tuple[AnalogDescription, int]:
    (dev_id,) = I32.unpack_from(d, off)
    name, off = read_cstring(d, off + 4, end)
    serial, off = read_cstring(d, off, end)
    _, _, n = I32X3.unpack_from(d, off)  # device type, channel data type, count
    names, off = _names(d, off + 12, end, n)
    return AnalogDescription(dev_id, name, serial, names), off


def _camera(d: bytes, off: int, end: int, v: tuple[int, int]) -> tuple[CameraDescription, int]:
    name, off = read_cstring(d, off, end)
    position = XYZ.unpack_from(d, off)
    orientation = _QUAT.unpack_from(d, off + 12)
    return CameraDescription(name, position, orientation), off + 28


def _asset(d: bytes, off: int, end: int, v: tuple[int, int]) -> tuple[AssetDescription, int]:
    name, off = read_cstring(d, off, end)
    asset_type, asset_id, n = I32X3.unpack_from(d, off)
    off += 12
    check_count(n, off, end, 20, "asset rigid body")
    bodies = []
    for _ in range(n):
        body, off = _rigid_body(d, off, end, v)
        bodies.append(body)
    (m,) = I32.unpack_from(d, off)
    off += 4
    check_count(m, off, end, 23, "asset marker")
    names = []
    for _ in range(m):
        marker_name, off = read_cstring(d, off, end)
        off += 22  # id int32, position 3 × float32, size float32, params int16
        names.append(marker_name)
    return AssetDescription(name, asset_type, asset_id, tuple(bodies), tuple(names)), off


_READERS = {0: _marker_set, 1: _rigid_body, 2: _skeleton, 3: _force_plate,
            4: _device, 5: _camera, 6: _asset}
_FIELDS = {0: "marker_sets", 1: "rigid_bodies", 2: "skeletons", 3: "force_plates",
           4: "devices", 5: "cameras", 6: "assets"}
#: The version from which a dataset type has the layout above.
_SINCE = {3: (3, 0), 4: (3, 0), 5: (3, 0), 6: (4, 1)}

__all__ = [
    "AnalogDescription", "AssetDescription", "CameraDescription", "MarkerSetDescription",
    "ModelDefinitions", "RigidBodyDescription", "SkeletonDescription", "decode_model_definitions",
]
