"""The frame receiver: resynchronisation after garbage, drops and counters (aria-protocol.md §5)."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from fleetctl_adapters.aria import PacketReceiver, frame

H = bytes.fromhex
VEL200 = H("FA FB 06 0B 3B C8 00 D3 3B")
SYNC1 = H("FA FB 03 01 00 01")
DOC_SIP = H(
    "FA FB 21 33 AF 07 00 00 00 04 45 01 45 01 79 00 00 00 04 03 00 00 01 03 DC 05 00 00 00 00 00 79 00 00 C6 93"
)


def payload_of(f: bytes) -> bytes:
    return f[3:-2]


def test_a_stray_header_byte_does_not_cost_the_next_frame():
    # ARIA's receiver loses this frame ([verified] in the document); ours re-tests the second FA.
    rx = PacketReceiver()
    assert rx.feed(b"\xfa" + VEL200) == [payload_of(VEL200)]
    assert rx.stats.junk_bytes == 1


def test_bad_checksum_is_dropped_counted_and_the_next_frame_kept():
    rx = PacketReceiver()
    bad = bytearray(VEL200)
    bad[5] ^= 0x10
    assert rx.feed(bytes(bad) + SYNC1) == [payload_of(SYNC1)]
    assert rx.stats.bad_checksum == 1 and rx.stats.packets == 1


def test_oversize_and_undersize_counts_are_dropped_and_counted():
    rx = PacketReceiver()
    assert rx.feed(b"\xfa\xfb\xc9" + b"\xfa\xfb\x02" + VEL200) == [payload_of(VEL200)]
    assert rx.stats.oversize == 1 and rx.stats.undersize == 1


def test_a_false_header_that_swallows_a_real_frame_gives_it_back():
    # FA FB 0A claims 10 bytes, which takes the whole VEL frame; its checksum fails,
    # and rescanning from the byte after the false FA finds the VEL frame.
    rx = PacketReceiver()
    assert rx.feed(b"\xfa\xfb\x0a" + VEL200 + b"\x55") == [payload_of(VEL200)]
    assert rx.stats.bad_checksum == 1


def test_byte_by_byte_feeding_assembles_the_document_sip():
    rx = PacketReceiver()
    out = []
    for b in DOC_SIP:
        out += rx.feed(bytes([b]))
    assert out == [payload_of(DOC_SIP)]


def test_a_stale_partial_frame_expires_and_releases_what_it_hid():
    rx = PacketReceiver(frame_timeout_s=0.5)
    assert rx.feed(b"\xfa\xfb\xc8" + VEL200, now=10.0) == []  # waiting for 200 bytes
    assert rx.feed(b"", now=10.4) == []
    assert rx.feed(b"", now=10.6) == [payload_of(VEL200)]
    assert rx.stats.timeouts >= 1 and rx.pending == 0


def test_a_slow_but_live_frame_is_not_expired():
    rx = PacketReceiver(frame_timeout_s=0.5)
    assert rx.feed(VEL200[:4], now=1.0) == []
    assert rx.feed(VEL200[4:], now=1.3) == [payload_of(VEL200)]
    assert rx.stats.timeouts == 0


# --- properties ----------------------------------------------------------------------

payloads = st.binary(min_size=1, max_size=198)
no_header = st.binary(max_size=40).map(lambda b: b.replace(b"\xfa", b"\x00"))
stray_headers = st.one_of(
    st.sampled_from([b"\xfa", b"\xfa\xfb", b"\xfa\xfb\xfa", b"\xfa\xfb\xff", b"\xfa\xfb\x01"]),
    st.integers(3, 200).map(lambda n: b"\xfa\xfb" + bytes([n])),  # a false header with a plausible count
)
garbage = st.one_of(
    st.binary(max_size=40),
    no_header,
    stray_headers,
    st.tuples(st.binary(max_size=8), stray_headers).map(b"".join),
)


def feed_in_chunks(rx: PacketReceiver, data: bytes, cuts: list[int], now: float | None = None) -> list[bytes]:
    out: list[bytes] = []
    last = 0
    for cut in sorted({c % (len(data) + 1) for c in cuts}) + [len(data)]:
        out += rx.feed(data[last:cut], now=now)
        last = cut
    return out


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(no_header, payloads), max_size=12), no_header, st.lists(st.integers(0, 10_000)))
def test_every_packet_after_header_free_garbage_is_received(items, tail, cuts):
    stream = b"".join(g + frame(p) for g, p in items) + tail
    rx = PacketReceiver()
    out = feed_in_chunks(rx, stream, cuts)
    assert out == [p for _, p in items]
    assert rx.stats.bad_checksum == 0


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(garbage, payloads), max_size=12), st.binary(max_size=30), st.lists(st.integers(0, 10_000)))
def test_random_bytes_never_crash_and_hide_no_packet(items, tail, cuts):
    stream = b"".join(g + frame(p) for g, p in items) + tail
    rx = PacketReceiver(frame_timeout_s=0.5)
    out = feed_in_chunks(rx, stream, cuts, now=0.0)
    assert rx.pending <= 203
    out += rx.feed(b"", now=1.0)  # the link goes quiet: stale partial frames expire
    sent = [p for _, p in items]
    # Garbage can forge a frame only by matching a 16-bit checksum; when none did,
    # nothing was lost, stray header bytes included.
    if all(p in sent for p in out):
        assert out == sent


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600), st.lists(st.integers(0, 10_000)))
def test_chunking_does_not_change_what_is_received(data, cuts):
    whole = PacketReceiver().feed(data)
    assert feed_in_chunks(PacketReceiver(), data, cuts) == whole
