"""The per-tick channels in protobuf: their schema, and templates that encode a run of
messages of one shape in one numpy scatter.

``/fleet/state``, ``/fleet/poses`` and ``/fleet/timing`` carry a message every tick, the
Foxglove view one every few. Their strings (ids, roles, body names) are constant for a run
and every number that varies is fixed-width (``double``, ``fixed32``, ``sfixed64``, a
``bool`` as one byte), so a message's bytes are the same every tick but for its numbers. A
:class:`Template` has the message built once, by the protobuf runtime or the Foxglove
SDK, with a distinct marker in every varying slot, and finds each marker in the bytes: a
tick's encoding is then a copy of those bytes with its numbers scattered in. No float is
formatted, NaN and infinities are carried as they are, and a reader gets back the very
doubles the loop used. A timestamp's varints are written padded to one length.

The schema is a ``FileDescriptorSet`` (package ``fleetctl``, proto2: every field set is
written, a false bool and a zero too, so a message's shape never depends on its values)
built here from :data:`MESSAGES`; Foxglove and any protobuf reader decode the channels
with it and nothing else.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from functools import cache
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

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
    file = descriptor_pb2.FileDescriptorProto(name="fleetctl.proto", package=PACKAGE, syntax="proto2")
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


_JSON = {"double": {"type": "number"}, "fixed32": {"type": "integer", "minimum": 0},
         "sfixed64": {"type": "integer"}, "bool": {"type": "boolean"},
         "map": {"type": "object", "additionalProperties": {"type": ["number", "null"]}}}
_JSON |= {kind: {"type": kind} for kind in ("number", "integer", "string", "boolean", "object")}


def json_schema(message: str, table: Mapping[str, tuple] = MESSAGES) -> dict:
    """The JSON schema of ``message`` of ``table`` as a dict (decoded, or in JSON where a
    non-finite double is null): every field required. ``table``: :data:`MESSAGES`, or a
    table of the same shape whose third items are the fields' descriptions and whose
    types are JSON's (a trailing ``?``: null allowed)."""
    properties = {}
    for name, kind, about in table[message]:
        one = dict(_JSON[kind.rstrip("?")] if kind.rstrip("?") in _JSON else json_schema(kind.rstrip("?"), table))
        if kind.endswith("?") or kind == "double":  # a double that is not finite is JSON's null
            one["type"] = [one["type"], "null"]
        if isinstance(about, str) and about:
            one["description"] = about
        properties[name.lstrip("*")] = {"type": "array", "items": one} if name.startswith("*") else one
    return {"type": "object", "required": list(properties), "properties": properties}


@cache
def _pool(schema: bytes) -> descriptor_pool.DescriptorPool:
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(schema).file:
        pool.Add(file)
    return pool


def message_class(name: str, schema: bytes | None = None) -> Any:
    """The protobuf runtime's class of message ``name`` (``fleetctl.FleetState``) declared
    in ``schema`` (a FileDescriptorSet; None: this package's)."""
    return message_factory.GetMessageClass(_pool(schema or descriptor_set()).FindMessageTypeByName(name))


# ------------------------------------------------------------------ templates

#: The kinds of slot: doubles, sfixed64 and fixed32 integers (the numbers), bools.
_DTYPES = {"d": "<f8", "q": "<i8", "I": "<u4", "b": "?"}
_NUMBERS = ("d", "q", "I")


#: The bytes of a ``google.protobuf.Timestamp``'s fields as written here: seconds and
#: nanoseconds each a varint of 5 bytes, padded with continuation bits as protobuf readers
#: accept, so that every time has one length and one template serves a run's every tick.
STAMP_WIDTH = 12


_SHIFTS = np.arange(0, 35, 7)
_MORE = np.array([0x80, 0x80, 0x80, 0x80, 0], dtype=np.int64)  # the continuation bits


def stamps(t_ns: Any) -> np.ndarray:
    """The timestamp fields of each clock time in ns (clamped at 0): k × STAMP_WIDTH bytes."""
    t = np.maximum(np.asarray(t_ns, dtype=np.int64).reshape(-1), 0)
    fields = np.stack(np.divmod(t, 1_000_000_000), axis=1)  # k × (seconds, nanoseconds)
    out = np.empty((len(t), 2, 6), dtype=np.uint8)
    out[:, :, 0] = (0x08, 0x10)  # the keys of fields 1 and 2, varints
    out[:, :, 1:] = (fields[:, :, None] >> _SHIFTS) & 0x7F | _MORE
    return out.reshape(len(t), STAMP_WIDTH)


def stamp_marker(seed: int = 0x35) -> int:
    """A clock time whose timestamp the SDK writes in STAMP_WIDTH bytes too (each field
    needs its 5 bytes), unlike any tick's."""
    return ((1 << 28) + seed) * 1_000_000_000 + (1 << 28) + seed


class Template:
    """Messages of one shape: ``build(d, q, I, b, t_ns)`` encodes one from its doubles,
    sfixed64 and fixed32 integers, bools (1-D arrays of ``counts``) and clock time (with
    ``stamped``: a marker time, whose timestamps become the slots of each tick's
    :func:`stamps`); :meth:`rows` encodes a run of them.

    The slots are found by building the message a few times from a base whose number
    bytes are all 1: in build s every byte of number j is 0x80 | the s-th 7 bits of j + 1,
    and bool j is bit s of j + 1. The bytes that differ from the base, and how, say whose
    they are: only a value's own bytes can change, so no constant is taken for a slot (a
    number is never 0 either, which proto3 would leave out). The timestamp, a varint, is
    found by a marker time. A last build with other values checks the result.

    :raises ValueError: a slot that is not fixed-width, or the check failing.
    """

    def __init__(self, build: Callable[..., bytes], counts: dict[str, int], stamped: bool = False):
        self.build, self.stamped = build, stamped
        self.counts = dict.fromkeys(_DTYPES, 0) | counts
        self.numbers = sum(self.counts[k] for k in _NUMBERS)
        self.template = np.frombuffer(self._build(np.ones(self.numbers, np.uint8), np.zeros(self.counts["b"], bool)),
                                      dtype=np.uint8)
        self.slots = self._locate()
        self.slots["r"] = self._find_stamps(self.template.tobytes())
        digits, flags = (0x40 | np.arange(self.numbers) % 61).astype(np.uint8), np.arange(self.counts["b"]) % 3 == 1
        check = self._build(digits, flags, seed=0x36)
        marks = stamps([stamp_marker(0x36)])
        if self.rows(1, **{k: v[None] for k, v in self._values(digits, flags).items()}, stamps=marks)[0] != check:
            raise ValueError("a template does not reproduce its message")

    def _values(self, digits: np.ndarray, flags: np.ndarray) -> dict[str, np.ndarray]:
        """The values of each kind: number j with every byte ``digits[j]``, the bools ``flags``."""
        out, at = {"b": flags}, 0
        for kind in _NUMBERS:
            size, count = np.dtype(_DTYPES[kind]).itemsize, self.counts[kind]
            out[kind], at = np.repeat(digits[at:at + count], size).view(_DTYPES[kind]), at + count
        return out

    def _build(self, digits: np.ndarray, flags: np.ndarray, seed: int = 0x35) -> bytes:
        stamp = stamp_marker(seed) if self.stamped else None
        values = self._values(digits, flags)
        return self.build(values["d"], values["q"], values["I"], values["b"], stamp)

    def _locate(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """kind → (byte offsets in the message, the index of each slot's value in a row)."""
        numbers, bools, base = np.arange(1, self.numbers + 1), np.arange(1, self.counts["b"] + 1), self.template
        code = {"n": np.zeros(len(base), np.int64), "b": np.zeros(len(base), np.int64)}  # j + 1 of a byte's value
        for s in range(max(-(-self.numbers.bit_length() // 7), self.counts["b"].bit_length())):
            data = np.frombuffer(self._build((0x80 | numbers >> 7 * s & 0x7F).astype(np.uint8),
                                             (bools >> s & 1).astype(bool)), dtype=np.uint8)
            if len(data) != len(base):
                raise ValueError("a slot is not fixed-width: the message's length depends on its values")
            number = (data != base) & (data >= 0x80)
            code["n"] |= np.where(number, (data & 0x7F).astype(np.int64) << 7 * s, 0)
            code["b"] |= ((data != base) & ~number).astype(np.int64) << s
        slots, first = {}, 1
        for kind in _DTYPES:
            width, count, of = np.dtype(_DTYPES[kind]).itemsize, self.counts[kind], code["b" if kind == "b" else "n"]
            at = np.flatnonzero((of >= first) & (of < first + count))
            starts = at[::width]
            if len(at) % width or not np.array_equal(at, (starts[:, None] + np.arange(width)).ravel()):
                raise ValueError(f"a slot of kind {kind} is not {width} bytes in a row")
            slots[kind] = (at, (of[starts] - first).astype(np.intp))
            first = 1 if kind == "I" else first + count
        return slots

    def _find_stamps(self, data: bytes) -> np.ndarray:
        """Every offset of the marker time's timestamp (a message may stamp several parts)."""
        if not self.stamped:
            return np.zeros(0, dtype=np.intp)
        marker = stamps([stamp_marker()])[0].tobytes()
        starts = [m.start() for m in re.finditer(re.escape(marker), data)]
        return (np.array(starts, dtype=np.intp)[:, None] + np.arange(STAMP_WIDTH)).ravel()

    def rows(self, k: int, d: Any = (), q: Any = (), I: Any = (), b: Any = (),  # noqa: E741
             stamps: np.ndarray | None = None) -> list[bytes]:
        """``k`` messages, one per row of each argument (k × its count; ``stamps``: each
        message's :func:`stamps`)."""
        out = np.empty((k, len(self.template)), dtype=np.uint8)
        out[:] = self.template
        for kind, values in (("d", d), ("q", q), ("I", I), ("b", b)):
            dst, src = self.slots[kind]
            if len(dst):
                taken = np.take(np.asarray(values, dtype=_DTYPES[kind]).reshape(k, -1), src, axis=1)  # C order
                out[:, dst] = taken.view(np.uint8)
        if len(self.slots["r"]):
            out[:, self.slots["r"]] = np.tile(stamps, len(self.slots["r"]) // STAMP_WIDTH)
        return [row.tobytes() for row in out]
