"""The frame receiver: resynchronisation after garbage, drops and counters (aria-protocol.md §5)."""

from __future__ import annotations

import pytest
from fleetctl_adapters.aria import (
    PacketReceiver,
    checksum,
    frame,
    plausible_server_frame,
)
from hypothesis import given, settings
from hypothesis import strategies as st

H = bytes.fromhex
VEL200 = H("FA FB 06 0B 3B C8 00 D3 3B")
SYNC1 = H("FA FB 03 01 00 01")
DOC_SIP = H(
    "FA FB 21 33 AF 07 00 00 00 04 45 01 45 01 79 00 00 00 04 03 00 00 01 03 DC 05 00 00 00 00 00 79 00 00 C6 93"
)

#: The SIP of the issue report: type 0x32, zero pose, battery 0x7D, no sonar (25 bytes: amigo).
ISSUE_SIP = H("fafb1b32000000000000000000007d00000000000000000000000000327d")


def payload_of(f: bytes) -> bytes:
    return f[3:-2]


def test_the_issue_sip_is_a_valid_frame():
    # Checked by the document's algorithm, not by the receiver under test.
    assert ISSUE_SIP[:2] == H("FA FB") and ISSUE_SIP[2] == len(ISSUE_SIP) - 3
    assert checksum(ISSUE_SIP[3:-2]) == int.from_bytes(ISSUE_SIP[-2:], "big")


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


def test_a_complete_frame_inside_a_partial_one_shows_the_partial_one_false():
    # FA FB C8 claims 200 bytes; a robot sends a frame's bytes back to back, so a
    # complete valid frame inside them means the header was false: no waiting.
    rx = PacketReceiver(frame_timeout_s=0.5)
    assert rx.feed(b"\xfa\xfb\xc8" + VEL200, now=10.0) == [payload_of(VEL200)]
    assert rx.stats.overtaken == 1 and rx.pending == 0


def test_a_stale_partial_frame_expires_and_releases_what_it_hid():
    rx = PacketReceiver(frame_timeout_s=0.5)
    assert rx.feed(b"\xfa\xfb\xc8" + VEL200[:5], now=10.0) == []  # waiting for 200 bytes
    assert rx.feed(b"", now=10.4) == []
    assert rx.feed(b"", now=10.6) == []  # expired; the VEL header is as old and goes too
    assert rx.stats.timeouts == 2 and rx.pending == 0


def test_an_expired_false_header_keeps_the_younger_frame_behind_it():
    # A false header at 0.0 expires at 0.55; the SIP whose header came at 0.45 is
    # only 0.1 s old and must stay, not go down with everything buffered.
    rx = PacketReceiver(frame_timeout_s=0.5)
    assert rx.feed(H("FA FB C8"), now=0.0) == []
    assert rx.feed(ISSUE_SIP[:10], now=0.45) == []
    assert rx.feed(b"", now=0.55) == []
    assert rx.stats.timeouts == 1 and rx.pending == 10
    assert rx.feed(ISSUE_SIP[10:], now=0.6) == [payload_of(ISSUE_SIP)]


@pytest.mark.parametrize("check", [None, plausible_server_frame], ids=["raw", "server"])
def test_a_stray_header_before_a_sip_split_across_its_expiry_costs_nothing(check):
    rx = PacketReceiver(frame_timeout_s=0.5, check=check)
    out = rx.feed(H("FA FB C8"), 0.0) + rx.feed(ISSUE_SIP[:10], 0.45) + rx.feed(ISSUE_SIP[10:], 0.55)
    assert out == [payload_of(ISSUE_SIP)]


def test_junk_that_forms_a_checksum_valid_frame_of_impossible_type_is_rejected():
    # FA FB 04 FA FB: a 2-byte payload FA FB whose "checksum" is the SIP's own header.
    # 0xFA is no server packet type (§4), so it is a false header and the SIP survives.
    data = H("FA FB 04 FA FB") + ISSUE_SIP + bytes(203)
    rx = PacketReceiver(check=plausible_server_frame)
    assert rx.feed(data) == [payload_of(ISSUE_SIP)]
    assert rx.stats.rejected == 1 and rx.stats.packets == 1
    rx = PacketReceiver(check=plausible_server_frame)  # the same fed byte by byte
    assert [p for b in data for p in rx.feed(bytes([b]))] == [payload_of(ISSUE_SIP)]


def test_a_slow_but_live_frame_is_not_expired():
    rx = PacketReceiver(frame_timeout_s=0.5)
    assert rx.feed(VEL200[:4], now=1.0) == []
    assert rx.feed(VEL200[4:], now=1.3) == [payload_of(VEL200)]
    assert rx.stats.timeouts == 0


SYNC2_REPLY = H(
    "FA FB 19 02 4D 69 6E 69 45 6D 75 00 50 69 6F 6E 65 65 72 00 61 6D 69 67 6F 00 55 44"
)  # worked example 7


def sip_frame(sonar: list[tuple[int, int]], tail: bytes = bytes(5)) -> bytes:
    """A SIP (§4): 19 bytes of fixed fields, the sonar count, its readings, then ``tail``."""
    fixed = bytes([0x32]) + bytes(18) + bytes([len(sonar)])
    readings = b"".join(bytes([n]) + r.to_bytes(2, "little") for n, r in sonar)
    return frame(fixed + readings + tail)


@pytest.mark.parametrize(
    "f",
    [H("FA FB 03 00 00 00"), SYNC1, SYNC2_REPLY, DOC_SIP, ISSUE_SIP,
     sip_frame([(3, 1500), (4, 900)]), frame(b"\x20" + bytes(40)), frame(b"\xff")],
    ids=["sync0-echo", "sync1-echo", "sync2-reply", "doc-sip", "issue-sip", "sip-2-sonar", "config", "reset"],
)
def test_documented_server_packets_are_plausible_and_received(f):
    assert plausible_server_frame(bytearray(f), f[2])
    assert PacketReceiver(check=plausible_server_frame).feed(f) == [payload_of(f)]


@pytest.mark.parametrize(
    "f",
    [VEL200, frame(b"\xfa\xfb"), frame(bytes([0x32]) + bytes(18)), 
     frame(bytes([0x33]) + bytes(18) + bytes([3]) + bytes(6)), frame(b"\x02\x00\x00")],
    ids=["client-command", "type-0xFA", "sip-under-20", "sip-short-of-its-sonar", "sync2-without-3-strings"],
)
def test_checksum_valid_frames_a_robot_cannot_send_are_rejected(f):
    rx = PacketReceiver(check=plausible_server_frame)
    assert rx.feed(f + SYNC1) == [payload_of(SYNC1)]
    assert rx.stats.rejected == 1 and rx.stats.bad_checksum == 0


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


# --- a 9600-baud SIP stream with a stray header once a second ---------------------

BYTE_S = 1 / 960  # 8N1 at 9600 baud: 10 bits a byte
SIP_PERIOD_S = 0.1  # the default SIP cycle (§4)
SLOTS = round(SIP_PERIOD_S / BYTE_S)  # byte times in one SIP cycle: 96


def numbered_sip(k: int) -> bytes:
    """The issue's SIP with its x counter set to ``k``, so every SIP is told apart."""
    p = bytearray(payload_of(ISSUE_SIP))
    p[1:3] = (k & 0x7FFF).to_bytes(2, "little")
    return frame(bytes(p))


def serial_run(rx: PacketReceiver, stray: bytes, slot: int, poll_s: float, poll_phase: float, seconds: float = 3.0):
    """Feed ``rx`` a SIP every cycle, with ``stray`` starting ``slot`` byte times into
    every tenth cycle (once a second), as a reader polling every ``poll_s`` would.

    Returns (sent, delivered): the SIP payloads with the time each finished arriving,
    and the payloads received with the time of the poll that returned them.
    """
    arrivals: list[tuple[float, int]] = []
    sent: list[tuple[bytes, float]] = []
    for k in range(round(seconds / SIP_PERIOD_S)):
        t0 = k * SIP_PERIOD_S
        f = numbered_sip(k)
        arrivals += [(t0 + (i + 1) * BYTE_S, b) for i, b in enumerate(f)]
        sent.append((payload_of(f), t0 + len(f) * BYTE_S))
        if k % 10 == 5:
            arrivals += [(t0 + (slot + i + 1) * BYTE_S, b) for i, b in enumerate(stray)]
    arrivals.sort(key=lambda a: a[0])
    delivered: list[tuple[bytes, float]] = []
    i, t = 0, poll_phase
    while i < len(arrivals):
        j = i
        while j < len(arrivals) and arrivals[j][0] <= t:
            j += 1
        delivered += [(p, t) for p in rx.feed(bytes(b for _, b in arrivals[i:j]), now=t)]
        i, t = j, t + poll_s
    delivered += [(p, t + 1.0) for p in rx.feed(b"", now=t + 1.0)]  # quiet line: stale frames expire
    return sent, delivered


SIP_BYTES = len(ISSUE_SIP)
stray_after_sips = st.one_of(
    st.just(H("FA FB C8")),
    st.integers(0, 255).map(lambda n: H("FA FB") + bytes([n])),
    # a false header of a plausible type and count, then junk: only the real SIP after it can unmask it
    st.tuples(st.integers(3, 200), st.sampled_from([0x00, 0x02, 0x20, 0x32, 0x33, 0xFF]), st.binary(max_size=4))
    .map(lambda t: H("FA FB") + bytes([t[0], t[1]]) + t[2].replace(b"\xfa", b"\x00")),
)


@settings(max_examples=200, deadline=None)
@given(
    stray=stray_after_sips,
    slot=st.integers(SIP_BYTES, SLOTS - 8),  # anywhere in the idle gap, ending before the next SIP
    poll_s=st.sampled_from([0.001, 0.002, 0.005, 0.01, 0.02]),
    poll_phase=st.floats(0.0, 0.02),
    check=st.sampled_from([None, plausible_server_frame]),
)
def test_a_stray_header_once_a_second_loses_no_sip_and_delays_none_a_cycle(stray, slot, poll_s, poll_phase, check):
    stray = stray[: SLOTS - slot]
    sent, delivered = serial_run(PacketReceiver(check=check), stray, slot, poll_s, poll_phase)
    assert [p for p, _ in delivered] == [p for p, _ in sent]
    late = max(td - ts for (_, ts), (_, td) in zip(sent, delivered))
    assert late <= SIP_PERIOD_S


def test_every_phase_of_a_stray_header_at_9600_baud_keeps_every_sip():
    # The issue's case, exhaustively: FA FB C8 at each byte slot of the idle gap,
    # read in 10 ms polls at two phases.
    for check in (None, plausible_server_frame):
        for slot in range(SIP_BYTES, SLOTS - 2):
            for poll_phase in (0.0, 0.005):
                sent, delivered = serial_run(PacketReceiver(check=check), H("FA FB C8"), slot, 0.01, poll_phase)
                assert [p for p, _ in delivered] == [p for p, _ in sent], (check, slot, poll_phase)
                assert max(td - ts for (_, ts), (_, td) in zip(sent, delivered)) <= SIP_PERIOD_S
