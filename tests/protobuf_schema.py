"""A protobuf decoder driven by the schema an MCAP channel declares (a FileDescriptorSet),
written from the protobuf encoding and descriptor.proto, so that a test reads Foxglove's
channels the way any reader would, with nothing but the file: no plugin, no generated code.

Strict: a field the schema does not declare, or a wire type that does not match the
declared type, is an error.
"""

from __future__ import annotations

import struct

_VARINT, _I64, _LEN, _I32 = 0, 1, 2, 5
_DOUBLE, _FLOAT, _INT64, _UINT64, _INT32, _FIXED64, _FIXED32, _BOOL, _STRING = 1, 2, 3, 4, 5, 6, 7, 8, 9
_MESSAGE, _BYTES, _UINT32, _ENUM, _SFIXED32, _SFIXED64, _SINT32, _SINT64 = 11, 12, 13, 14, 15, 16, 17, 18
_WIRE = {_DOUBLE: _I64, _FIXED64: _I64, _SFIXED64: _I64, _FLOAT: _I32, _FIXED32: _I32, _SFIXED32: _I32,
         _STRING: _LEN, _BYTES: _LEN, _MESSAGE: _LEN}  # the rest: varint
_REPEATED = 3


class SchemaError(ValueError):
    """A message that does not follow its declared schema."""


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = out = 0
    while True:
        if i >= len(buf):
            raise SchemaError("truncated varint")
        b = buf[i]
        out |= (b & 0x7F) << shift
        i += 1
        if not b & 0x80:
            return out, i
        shift += 7


def wire_fields(buf: bytes):
    """(field number, wire type, raw value) of every field of an encoded message."""
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == _VARINT:
            value, i = _varint(buf, i)
        elif wire == _I64:
            value, i = buf[i:i + 8], i + 8
        elif wire == _I32:
            value, i = buf[i:i + 4], i + 4
        elif wire == _LEN:
            n, i = _varint(buf, i)
            value, i = buf[i:i + n], i + n
        else:
            raise SchemaError(f"wire type {wire} of field {number}")
        if i > len(buf):
            raise SchemaError(f"field {number} runs past the message")
        yield number, wire, value


def _scalar(kind: int, wire: int, raw):
    if kind == _DOUBLE:
        return struct.unpack("<d", raw)[0]
    if kind == _FLOAT:
        return struct.unpack("<f", raw)[0]
    if kind in (_FIXED64,):
        return struct.unpack("<Q", raw)[0]
    if kind == _SFIXED64:
        return struct.unpack("<q", raw)[0]
    if kind == _FIXED32:
        return struct.unpack("<I", raw)[0]
    if kind == _SFIXED32:
        return struct.unpack("<i", raw)[0]
    if kind == _BOOL:
        return bool(raw)
    if kind in (_SINT32, _SINT64):
        return (raw >> 1) ^ -(raw & 1)
    if kind in (_INT32, _INT64):
        return raw - (1 << 64) if raw >= 1 << 63 else raw
    if kind == _STRING:
        return raw.decode("utf-8")
    if kind == _BYTES:
        return bytes(raw)
    return raw  # uint32, uint64, enum


class Schema:
    """The message types of one FileDescriptorSet, by full name (``foxglove.Pose``)."""

    def __init__(self, descriptor_set: bytes):
        self.types: dict[str, dict[int, tuple[str, int, int, str]]] = {}
        for number, _, file in wire_fields(descriptor_set):
            if number != 1:
                continue
            package = ""
            messages = []
            for n, _, v in wire_fields(file):
                if n == 2:
                    package = v.decode()
                elif n == 4:
                    messages.append(v)
            for m in messages:
                self._message(package, m)

    def _message(self, scope: str, data: bytes) -> None:
        name, fields, nested = "", {}, []
        for n, _, v in wire_fields(data):
            if n == 1:
                name = v.decode()
            elif n == 2:
                f = {k: val for k, _, val in wire_fields(v)}
                fields[f[3]] = (f[1].decode(), f.get(4, 1), f[5], f.get(6, b"").decode().lstrip("."))
            elif n == 3:
                nested.append(v)
        full = f"{scope}.{name}" if scope else name
        self.types[full] = fields
        for m in nested:
            self._message(full, m)

    def decode(self, type_name: str, buf: bytes) -> dict:
        """The message as a dict of field name → value (repeated fields as lists)."""
        try:
            fields = self.types[type_name]
        except KeyError:
            raise SchemaError(f"type {type_name} is not in the schema") from None
        out: dict = {}
        for number, wire, raw in wire_fields(buf):
            if number not in fields:
                raise SchemaError(f"{type_name}: field {number} is not declared")
            name, label, kind, sub = fields[number]
            expected = _WIRE.get(kind, _VARINT)
            if label == _REPEATED and wire == _LEN and expected != _LEN:  # packed scalars
                values = []
                if expected == _VARINT:
                    i = 0
                    while i < len(raw):
                        x, i = _varint(raw, i)
                        values.append(_scalar(kind, wire, x))
                else:
                    size = 8 if expected == _I64 else 4
                    values = [_scalar(kind, wire, raw[i:i + size]) for i in range(0, len(raw), size)]
                out.setdefault(name, []).extend(values)
                continue
            if wire != expected:
                raise SchemaError(f"{type_name}.{name}: wire type {wire}, declared {expected}")
            value = self.decode(sub, raw) if kind == _MESSAGE else _scalar(kind, wire, raw)
            if label == _REPEATED:
                out.setdefault(name, []).append(value)
            else:
                out[name] = value
        return out
