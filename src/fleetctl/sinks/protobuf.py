"""The per-tick channels in protobuf: their schema and an encoder from fixed layouts.

``/fleet/state``, ``/fleet/poses`` and ``/fleet/timing`` carry a message every tick. Their
strings (ids, roles, body names) are constant for a run and every number is fixed-width
(``double``, ``fixed32``, ``sfixed64``, a ``bool`` as one byte), so a message's bytes are
the same every tick but for its numbers: the layout is built once and a tick's encoding is
one numpy scatter of its numbers into a copy. No float is formatted, NaN and infinities
are carried as they are, and a reader gets back the very doubles the loop used.

The schema is a ``FileDescriptorSet`` (package ``fleetctl``) built here from
:data:`MESSAGES`; Foxglove and any protobuf reader decode the channels with it and nothing
else; :mod:`fleetctl.sinks.reading` decodes them with the ``protobuf`` library.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cache, lru_cache
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2

PACKAGE = "fleetctl"

#: message → its fields (name, type, number; a leading ``*`` repeats it). A type that is
#: not a protobuf scalar is a message of this package; ``map`` is map<string, double>.
MESSAGES: dict[str, tuple[tuple[str, str, int], ...]] = {
    "Vec2": (("x", "double", 1), ("y", "double", 2)),
    "Pose2": (("x", "double", 1), ("y", "double", 2), ("theta", "double", 3)),
    "Reference": (("x", "double", 1), ("y", "double", 2), ("vx", "double", 3), ("vy", "double", 4)),
    "Robot": (("id", "string", 1), ("role", "string", 2), ("pose", "Pose2", 3), ("pose_valid", "bool", 4),
              ("front", "Vec2", 5), ("target", "Vec2", 6), ("nominal", "Vec2", 7), ("repulsive", "Vec2", 8),
              ("u", "Vec2", 9), ("v", "double", 10), ("w", "double", 11), ("saturated", "bool", 12),
              ("stopped", "bool", 13)),
    "FleetState": (("t", "double", 1), ("tick", "fixed32", 2), ("reference", "Reference", 3),
                   ("*robots", "Robot", 4)),
    "Body": (("name", "string", 1), ("x", "double", 2), ("y", "double", 3), ("theta", "double", 4),
             ("valid", "bool", 5)),
    "PoseFrame": (("tick", "fixed32", 1), ("capture_ns", "sfixed64", 2), ("receive_ns", "sfixed64", 3),
                  ("frame_number", "sfixed64", 4), ("latency", "map", 5), ("*bodies", "Body", 6)),
    "LoopTiming": (("tick", "fixed32", 1), ("t_ns", "sfixed64", 2), ("now_ns", "sfixed64", 3),
                   ("lateness_s", "double", 4), ("compute_s", "double", 5), ("dropped", "fixed32", 6),
                   ("*send_failed", "string", 7)),
}

_F = descriptor_pb2.FieldDescriptorProto
_SCALARS = {"double": _F.TYPE_DOUBLE, "fixed32": _F.TYPE_FIXED32, "sfixed64": _F.TYPE_SFIXED64,
            "bool": _F.TYPE_BOOL, "string": _F.TYPE_STRING}


@cache
def descriptor_set() -> bytes:
    """The schema of every message of :data:`MESSAGES`, a serialized FileDescriptorSet."""
    file = descriptor_pb2.FileDescriptorProto(name="fleetctl.proto", package=PACKAGE, syntax="proto3")
    for name, fields in MESSAGES.items():
        message = file.message_type.add(name=name)
        for field_name, kind, number in fields:
            repeated = field_name.startswith("*")
            f = message.field.add(name=field_name.lstrip("*"), number=number, json_name=field_name.lstrip("*"),
                                  label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL)
            if kind == "map":
                entry = message.nested_type.add(name=f"{f.name.capitalize()}Entry")
                entry.options.map_entry = True
                entry.field.add(name="key", number=1, type=_F.TYPE_STRING, label=_F.LABEL_OPTIONAL)
                entry.field.add(name="value", number=2, type=_F.TYPE_DOUBLE, label=_F.LABEL_OPTIONAL)
                f.label, f.type, f.type_name = _F.LABEL_REPEATED, _F.TYPE_MESSAGE, f".{PACKAGE}.{name}.{entry.name}"
            elif kind in _SCALARS:
                f.type = _SCALARS[kind]
            else:
                f.type, f.type_name = _F.TYPE_MESSAGE, f".{PACKAGE}.{kind}"
    return descriptor_pb2.FileDescriptorSet(file=[file]).SerializeToString()


_JSON = {"double": {"type": ["number", "null"]}, "fixed32": {"type": "integer", "minimum": 0},
         "sfixed64": {"type": "integer"}, "bool": {"type": "boolean"}, "string": {"type": "string"},
         "map": {"type": "object", "additionalProperties": {"type": ["number", "null"]}}}


def json_schema(message: str) -> dict:
    """The JSON schema of ``message`` of :data:`MESSAGES` as a dict (decoded, or in JSON
    where a non-finite double is null): every field required."""
    properties = {}
    for name, kind, _ in MESSAGES[message]:
        one = _JSON[kind] if kind in _JSON else json_schema(kind)
        properties[name.lstrip("*")] = {"type": "array", "items": one} if name.startswith("*") else one
    return {"type": "object", "required": list(properties), "properties": properties}


# ------------------------------------------------------------------ fixed layouts

_WIDTH = {"d": 8, "I": 4, "q": 8, "?": 1}
_WIRE = {"d": 1, "q": 1, "I": 5, "?": 0}
_KIND = {"double": "d", "fixed32": "I", "sfixed64": "q", "bool": "?"}


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        out.append(low | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _key(number: int, wire: int) -> bytes:
    return _varint(number << 3 | wire)


@lru_cache(maxsize=256)  # a tick's stamp serves several of its messages
def timestamp_body(t_ns: int) -> bytes:
    """The fields of a ``google.protobuf.Timestamp`` at ``t_ns`` (clamped at 0)."""
    sec, nsec = divmod(max(0, int(t_ns)), 1_000_000_000)
    return _key(1, 0) + _varint(sec) + _key(2, 0) + _varint(nsec)


def string_field(number: int, text: str) -> bytes:
    """A length-delimited field holding ``text``."""
    data = text.encode()
    return _key(number, 2) + _varint(len(data)) + data


class Layout:
    """A message's bytes with a slot for each fixed-width number, in the order written."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.slots: list[tuple[str, int]] = []  # (kind, offset)

    def number(self, field: int, kind: str) -> Layout:
        """A ``d`` (double), ``I`` (fixed32), ``q`` (sfixed64) or ``?`` (bool) slot."""
        self.data += _key(field, _WIRE[kind])
        self.slots.append((kind, len(self.data)))
        self.data += bytes(_WIDTH[kind])
        return self

    def constant(self, field: int, value: float) -> Layout:
        """A double that is the same in every message."""
        self.data += _key(field, 1) + np.float64(value).astype("<f8").tobytes()
        return self

    def enum(self, field: int, value: int) -> Layout:
        """An enum (or other varint) that is the same in every message."""
        self.data += _key(field, 0) + _varint(value)
        return self

    def doubles(self, *values: float | None) -> Layout:
        """Fields 1, 2, … of a message of doubles (a Vector3, a Color): a slot for each
        None, the others constant."""
        for field, value in enumerate(values, 1):
            self.number(field, "d") if value is None else self.constant(field, value)
        return self

    def raw(self, width: int) -> Layout:
        """A slot of ``width`` bytes (every raw slot of a message gets the same bytes)."""
        self.slots.append((f"r{width}", len(self.data)))
        self.data += bytes(width)
        return self

    def string(self, field: int, text: str) -> Layout:
        self.data += string_field(field, text)
        return self

    def message(self, field: int, inner: Layout) -> Layout:
        self.data += _key(field, 2) + _varint(len(inner.data))
        self.slots += [(kind, len(self.data) + at) for kind, at in inner.slots]
        self.data += inner.data
        return self

    def of(self, message: str, strings: Mapping[str, str] = {}, parts: Mapping[str, Any] = {}) -> Layout:
        """Every field of ``message`` in number order: its strings from ``strings``, its
        messages built the same way (a repeated one from the list of Layouts in ``parts``)."""
        for name, kind, number in MESSAGES[message]:
            name = name.lstrip("*")
            if kind in _KIND:
                self.number(number, _KIND[kind])
            elif kind == "string":
                if name in strings:
                    self.string(number, strings[name])
            elif isinstance(parts.get(name), list):
                for part in parts[name]:
                    self.message(number, part)
            elif name in parts:
                self.message(number, parts[name])
            else:
                self.message(number, Layout().of(kind))
        return self

    def encoder(self) -> Encoder:
        return Encoder(self)


class Encoder:
    """Fills a :class:`Layout`'s slots for a run of messages: each argument the numbers of
    that kind in slot order (``d`` doubles, ``I`` fixed32, ``q`` sfixed64, ``b``
    bools, ``r`` the raw slots' bytes), one numpy scatter per kind."""

    _DTYPE = {"d": "<f8", "I": "<u4", "q": "<i8"}

    def __init__(self, layout: Layout):
        self.template = np.frombuffer(bytes(layout.data), dtype=np.uint8)
        at = {kind: np.array([o for k, o in layout.slots if k == kind], dtype=np.intp) for kind in _WIDTH}
        self.numbers = {kind: (at[kind][:, None] + np.arange(_WIDTH[kind])).ravel()
                        for kind in self._DTYPE if len(at[kind])}
        self.bools = at["?"]
        raw = [(o, int(k[1:])) for k, o in layout.slots if k.startswith("r")]
        self.raw = np.array([o + i for o, w in raw for i in range(w)], dtype=np.intp)
        self.raw_count = len(raw)

    def rows(self, k: int, d: Any = (), I: Any = (), q: Any = (), b: Any = (), r: Any = ()) -> np.ndarray:  # noqa: E741
        """``k`` messages, one per row of each argument (k × its slots): k × size bytes."""
        out = np.empty((k, len(self.template)), dtype=np.uint8)
        out[:] = self.template
        for kind, values in (("d", d), ("I", I), ("q", q)):
            if kind in self.numbers:
                out[:, self.numbers[kind]] = np.ascontiguousarray(values, dtype=self._DTYPE[kind]).reshape(k, -1).view(
                    np.uint8)
        if len(self.bools):
            out[:, self.bools] = np.asarray(b, dtype=bool).reshape(k, -1)
        if self.raw_count:
            out[:, self.raw] = np.tile(np.asarray(r, dtype=np.uint8).reshape(k, -1), self.raw_count)
        return out
