"""Mutated and truncated real datagrams: the decoder returns a message or a
counted DecodeError, never any other exception, and never allocates by a count
it has not checked."""

from __future__ import annotations

import struct

import pytest
from fleetctl_adapters.natnet import (
    ERROR_KINDS,
    DecodeError,
    FrameOfData,
    PacketDecoder,
    decode_frame,
    decode_model_definitions,
    decode_packet,
    decode_server_info,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from natnet_helpers import (
    V3,
    all_real_datagrams,
    build_frame,
    build_model_definitions,
    real_v3_content,
)
from test_natnet_v4 import MARKERS, RICH

VERSIONS = [(2, 5), (2, 7), (2, 9), (2, 10), (3, 0), (4, 0), (4, 1), (4, 2)]
DATAGRAMS = all_real_datagrams() + [
    build_frame(1, RICH), build_frame(2, real_v3_content()), build_frame(0, RICH | {"assets": []}),
    build_model_definitions(2, [("rigid_body", "a", 1, -1, (0, 0, 0), (0, 0, 0, 1), MARKERS),
                                ("marker_set", "a", ["M1"]), ("raw", 9, b"xyz")]),
]
SPECIAL_INTS = [-1, 0, 1, 2, 255, 65535, 2**31 - 1, -(2**31), 10_000]

_mutation = st.one_of(
    st.tuples(st.just("byte"), st.integers(0, 1 << 16), st.integers(0, 255)),
    st.tuples(st.just("int32"), st.integers(0, 1 << 16), st.sampled_from(SPECIAL_INTS)),
    st.tuples(st.just("cut"), st.integers(0, 1 << 16), st.just(0)),
    st.tuples(st.just("insert"), st.integers(0, 1 << 16), st.integers(0, 255)),
    st.tuples(st.just("delete"), st.integers(0, 1 << 16), st.just(0)),
)


@st.composite
def mutated(draw) -> bytes:
    data = bytearray(draw(st.sampled_from(DATAGRAMS)))
    for op, pos, value in draw(st.lists(_mutation, min_size=1, max_size=4)):
        pos = pos % (len(data) + 1)
        if op == "byte" and pos < len(data):
            data[pos] = value
        elif op == "int32" and pos + 4 <= len(data):
            struct.pack_into("<i", data, pos, value)
        elif op == "cut":
            del data[pos:]
        elif op == "insert":
            data.insert(pos, value)
        elif op == "delete" and pos < len(data):
            del data[pos]
    if len(data) >= 4 and draw(st.booleans()):  # a consistent header lets the damage reach the body
        struct.pack_into("<H", data, 2, min(len(data) - 4, 0xFFFF))
    return bytes(data)


def _read_every_section(frame: FrameOfData) -> None:
    for name in ("marker_sets", "other_markers", "skeletons", "assets", "labeled_markers",
                 "force_plates", "devices", "section_bytes"):
        try:
            getattr(frame, name)
        except DecodeError as exc:
            assert exc.kind in ERROR_KINDS


FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(mutated(), st.sampled_from(VERSIONS))
def test_frame_decoder_returns_a_frame_or_a_decode_error(data, version):
    try:
        frame = decode_frame(data, version)
    except DecodeError as exc:
        assert exc.kind in ERROR_KINDS
        return
    assert frame.size == len(data)
    _read_every_section(frame)


@FUZZ
@given(mutated(), st.sampled_from(VERSIONS))
def test_other_decoders_return_a_message_or_a_decode_error(data, version):
    for decode in (lambda d: decode_model_definitions(d, version), decode_server_info,
                   lambda d: decode_packet(d, version)):
        try:
            decode(data)
        except DecodeError as exc:
            assert exc.kind in ERROR_KINDS


@FUZZ
@given(st.lists(mutated(), min_size=1, max_size=5), st.sampled_from(VERSIONS))
def test_packet_decoder_counts_every_bad_datagram_and_never_raises(datagrams, version):
    decoder = PacketDecoder(version)
    for data in datagrams:
        before = sum(decoder.errors.values())
        msg = decoder.decode(data)
        assert (msg is None) == (sum(decoder.errors.values()) == before + 1)
    assert set(decoder.errors) == set(ERROR_KINDS)  # one fixed key per kind: bounded


@given(st.binary(max_size=600), st.sampled_from(VERSIONS))
@settings(max_examples=300, deadline=None)
def test_random_bytes(data, version):
    decoder = PacketDecoder(version)
    decoder.decode(data)
    decoder.decode(struct.pack("<HH", 7, len(data)) + data)


@pytest.mark.parametrize("data", all_real_datagrams()[:30], ids=lambda d: f"{len(d)}B")
def test_every_truncation_of_a_real_datagram_is_counted_as_truncated(data):
    decoder = PacketDecoder((3, 0))
    for cut in range(4, len(data)):
        assert decoder.decode(data[:cut]) is None
    assert decoder.errors["truncated"] == len(data) - 4
    assert decoder.decode(data[:3]) is None and decoder.errors["garbage"] == 1


@pytest.mark.parametrize("offset, what", [(12, "other markers"), (76, "rigid bodies"),
                                          (122, "labeled markers")])
def test_a_huge_count_is_rejected_before_anything_is_allocated(offset, what):
    data = bytearray((V3 / "mocapframe_packet_v3.bin").read_bytes())
    struct.pack_into("<i", data, offset, 2**31 - 1)
    with pytest.raises(DecodeError) as err:
        decode_frame(bytes(data), (3, 0))
    assert err.value.kind == "truncated", what
    struct.pack_into("<i", data, offset, -5)
    with pytest.raises(DecodeError) as err:
        decode_frame(bytes(data), (3, 0))
    assert err.value.kind == "garbage", what


def test_kinds_are_counted_by_kind():
    decoder = PacketDecoder((3, 0))
    frame = (V3 / "mocapframe_packet_v3.bin").read_bytes()
    assert decoder.decode(frame) is not None
    decoder.decode(frame[:100])  # truncated
    decoder.decode(frame + b"\0")  # oversized
    decoder.decode(struct.pack("<HH", 77, 0))  # unknown id
    decoder.decode(b"\x07")  # garbage
    v2_10 = (V3.parent.parent / "python_natnet_dev/test_data/mocapframe_packet_v2.bin").read_bytes()
    decoder.decode(v2_10)  # a 2.10 frame while the server speaks 3.0: its layout does not fit
    decoder.decode(frame[:-4] + b"\x01\0\0\0")  # a non-zero end-of-data tag
    assert sum(decoder.errors.values()) == 6
    assert decoder.errors["truncated"] == 1 and decoder.errors["oversized"] == 1
    assert decoder.errors["unknown_id"] == 1
    assert decoder.errors["wrong_version"] >= 1
    assert decoder.errors["garbage"] + decoder.errors["wrong_version"] == 3
