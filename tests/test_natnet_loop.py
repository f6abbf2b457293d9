"""A looping Motive take (playback) against reordered datagrams.

Motive's playback loops a take, so frame numbers and the take's timestamp go back
at every loop by the take's length, often far less than any fixed restart gap. A
reordered UDP datagram also carries an older number, but it was *sent* earlier:
its transmit stamp (natnet.md §3.2 rows 14-16, §5) is older. These tests hold the
source to that distinction, over real UDP on 127.0.0.1.
"""

from __future__ import annotations

import socket
import struct
import threading

import pytest
from fleetctl_adapters.natnet import FrameSequence, NatNetPoseSource
from fleetctl_adapters.natnet.decode import decode_frame
from natnet_helpers import fake_context, wait_for

from tools.natnet_streamer import BodyState, FrameContent, NatNetStreamer, encode_frame

FREQ = 10_000_000
TAKE = 500


@pytest.fixture
def rig():
    made: list = []

    def make(version: str, rate_hz: float, **kw):
        streamer = NatNetStreamer({"amigo1": 1}, lambda: {"amigo1": (0.5, 0.25, 0.1)},
                                  version=version, rate_hz=rate_hz, clock_frequency=FREQ,
                                  **kw).start(stream=False)
        made.append(streamer)
        source = NatNetPoseSource({"server": "127.0.0.1", "command_port": streamer.command_port,
                                   "local_address": "127.0.0.1", "multicast": False,
                                   "stale_timeout_s": 0.25, "keepalive_interval_s": 0.1},
                                  fake_context("amigo1"))
        made.insert(0, source)
        source.start()
        return streamer, source

    yield make
    for thing in made:
        thing.close()


class Listener:
    def __init__(self) -> None:
        self.numbers: list[int] = []
        self.lock = threading.Lock()

    def __call__(self, frame) -> None:
        with self.lock:
            self.numbers.append(frame.frame_number)


@pytest.mark.parametrize("version, rate_hz", [("3.0", 500.0), ("4.1", 500.0), ("2.9", 300.0)])
def test_a_looping_500_frame_take_is_delivered_on_every_loop(rig, version, rate_hz):
    streamer, source = rig(version, rate_hz, loop_frames=TAKE)
    heard = Listener()
    source.add_listener(heard)
    streamer.resume_stream()
    # a little over two loops: two restarts
    wait_for(lambda: len(heard.numbers) >= 2 * TAKE + 100, what="two loops delivered")
    assert not source.status()["stale"]
    streamer.stop_stream()
    sent = [s.frame_number for s in streamer.sent]
    wait_for(lambda: len(heard.numbers) >= len(sent) or source.status()["frames_received"] >= len(sent),
             what="the last frames")
    # the take really looped on the wire: 1..500, 1..500, 1..
    assert sent[:TAKE] == list(range(1, TAKE + 1)) and sent[TAKE:2 * TAKE] == sent[:TAKE]
    assert heard.numbers == sent  # every frame of every loop, in order
    status = source.status()
    assert status["restarts"] == (len(sent) - 1) // TAKE >= 2
    assert (status["reordered"], status["duplicates"], status["dropped"]) == (0, 0, 0)


def test_the_streamers_loop_restarts_number_and_timestamp_in_edit_mode(rig):
    streamer, source = rig("3.0", 500.0, loop_frames=3)
    source.close()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as client:
        client.bind(("127.0.0.1", 0))
        client.settimeout(2.0)
        client.sendto(struct.pack("<HH", 0, 0), ("127.0.0.1", streamer.command_port))  # NAT_CONNECT
        assert struct.unpack_from("<H", client.recv(65536))[0] == 1  # NAT_SERVERINFO
        streamer.resume_stream()
        frames = []
        while len(frames) < 7:
            data = client.recv(65536)
            if data[:2] == b"\x07\x00":
                frames.append(decode_frame(data, (3, 0)))
        streamer.stop_stream()
    assert [f.frame_number for f in frames] == [1, 2, 3, 1, 2, 3, 1]
    assert [f.timestamp for f in frames] == pytest.approx([0, 0.002, 0.004] * 2 + [0])
    assert all(f.edit_mode for f in frames)  # frame params 0x04: playing a take back
    tx = [f.transmit_ticks for f in frames]
    assert tx == sorted(tx) and len(set(tx)) == 7  # stamped when sent: never back


def _frame(number: int, tx: int, version: str = "3.0") -> bytes:
    body = (BodyState(1, (0.5, 0.0, -0.25), (0.0, 0.0, 0.0, 1.0)),)
    return encode_frame(version, FrameContent(number, body, mid_exposure=tx - 50, data_received=tx - 20,
                                              transmit=tx, timestamp=number / 120))


def test_a_late_datagram_from_before_the_loop_is_not_delivered(rig):
    streamer, source = rig("3.0", 120.0)
    heard = Listener()
    source.add_listener(heard)
    period = FREQ // 120
    t0 = streamer.server_ticks()
    # ... 497, 498, [499 delayed], 500 | loop: 1, 2, then the late 499 arrives, then 3
    order = [(497, 0), (498, 1), (500, 3), (1, 4), (2, 5), (499, 2), (3, 6)]
    for number, k in order:
        streamer.send_raw(_frame(number, t0 + k * period))
    wait_for(lambda: source.status()["frames_received"] == len(order), what="all frames")
    assert heard.numbers == [497, 498, 500, 1, 2, 3]
    status = source.status()
    assert (status["restarts"], status["reordered"], status["dropped"]) == (1, 1, 1)


# ---------------------------------------------------------------- FrameSequence alone


def test_sequence_take_loops_of_any_length_are_restarts():
    for take in (2, 10, 500, 999):
        seq = FrameSequence()
        numbers = [1 + k % take for k in range(3 * take)]
        assert all(seq.accept(n, 10 * k, order_ns=10 * k) for k, n in enumerate(numbers))
        assert (seq.restarts, seq.reordered, seq.dropped) == (2, 0, 0)


def test_sequence_reordered_and_duplicated_datagrams_are_discarded():
    seq = FrameSequence()
    got = [seq.accept(n, o, order_ns=o) for n, o in ((10, 100), (12, 120), (11, 110), (12, 120), (13, 130))]
    assert got == [True, True, False, False, True]
    assert (seq.reordered, seq.duplicates, seq.dropped, seq.restarts) == (1, 1, 1, 0)


def test_sequence_server_clock_reset_is_a_restart_not_a_reorder():
    seq = FrameSequence(max_late_ns=2_000_000_000)
    assert seq.accept(5000, 0, order_ns=10**13)
    assert not seq.accept(4990, 0, order_ns=10**13 - 10**8)  # 0.1 s older: late
    assert seq.accept(1, 0, order_ns=10**9)  # hours older: the Motive PC rebooted
    assert seq.accept(2, 0, order_ns=10**9 + 10**7)
    assert (seq.restarts, seq.reordered) == (1, 1)


def test_sequence_without_send_order_keeps_the_gap_rule():
    seq = FrameSequence(restart_gap=100)
    assert seq.accept(500, 1000)
    assert not seq.accept(450, 2000)  # 50 back: could be a late datagram, not a restart
    assert seq.accept(10, 3000)
