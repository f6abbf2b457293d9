"""Start-up diagnostics: status() says what arrived, describe_failure() says why no
pose did. Each case is staged over real UDP on 127.0.0.1 against the streamer.
"""

from __future__ import annotations

import random

import pytest
from fleetctl_adapters.natnet import NatNetPoseSource
from natnet_helpers import fake_context, require_loopback_multicast, wait_for

from tools.natnet_streamer import NatNetStreamer

FREQ = 10_000_000


@pytest.fixture
def rig():
    made: list = []

    def make_streamer(version="3.0", stream=True, bodies=None, **kw):
        s = NatNetStreamer(bodies or {"amigo1": 1}, version=version, clock_frequency=FREQ, rate_hz=200.0,
                           **kw).start(stream=stream)
        made.append(s)
        return s

    def make_source(*bodies, **settings):
        cfg = {"server": "127.0.0.1", "local_address": "127.0.0.1", "connect_timeout_s": 1.0,
               "keepalive_interval_s": 0.1} | settings
        source = NatNetPoseSource(cfg, fake_context(*(bodies or ("amigo1",))))
        made.insert(0, source)
        source.start()
        return source

    yield make_streamer, make_source
    for thing in made:
        thing.close()


def _one_paragraph(text: str) -> str:
    assert text and "\n" not in text
    return text


def test_a_wrong_version_is_named_with_the_version_the_stream_has(rig):
    require_loopback_multicast()
    make_streamer, make_source = rig
    streamer = make_streamer("4.1", multicast=True)
    # no handshake: the version comes from the settings, and it is wrong
    source = make_source(handshake=False, natnet_version="3.0", clock_frequency_hz=FREQ,
                         multicast=True, data_port=streamer.data_port)
    wait_for(lambda: source.status()["datagrams_received"] >= 40, what="datagrams")
    status = source.status()
    assert status["frames_received"] == 0 and status["datagrams_decoded"] == 0
    assert status["errors_total"] == status["datagrams_received"]
    assert status["version_from"] == "settings" and status["versions_advertised"] == []
    assert set(status["versions_seen"]) == {"4.1-4.x"}
    text = _one_paragraph(source.describe_failure())
    assert "datagrams, 0 decoded" in text and "NatNet 4.1" in text and "3.0" in text
    assert "pose_source.settings.natnet_version" in text


def test_garbage_is_told_apart_from_a_wrong_version(rig):
    make_streamer, make_source = rig
    streamer = make_streamer(stream=False)
    source = make_source(command_port=streamer.command_port, multicast=False)
    rng = random.Random(7)
    for _ in range(60):
        streamer.send_raw(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
    wait_for(lambda: source.status()["errors_total"] >= 60, what="60 bad datagrams")
    status = source.status()
    assert status["versions_advertised"] == ["3.0.0.0"] and status["version_from"] == "server"
    assert status["decoded"].get("frame", 0) == 0
    text = _one_paragraph(source.describe_failure())
    assert "no known NatNet layout reads them" in text
    assert "natnet_version" not in text  # not a version problem
    assert "other than Motive" in text


def test_a_handshake_but_no_frames(rig):
    make_streamer, make_source = rig
    streamer = make_streamer(stream=False)
    source = make_source(command_port=streamer.command_port, multicast=False)
    text = _one_paragraph(source.describe_failure())
    assert "Motive (Motive 2.1.0.0, NatNet 3.0.0.0) answered" in text and "no frame came" in text
    assert source.status()["datagrams_decoded"] >= 2  # server info and model definitions


def test_nothing_at_all(rig):
    require_loopback_multicast()
    _, make_source = rig
    source = make_source(handshake=False, natnet_version="3.0", clock_frequency_hz=FREQ,
                         multicast=True, data_port=0)
    text = _one_paragraph(source.describe_failure())
    assert text.startswith("No NatNet datagram arrived at all") and "Broadcast Frame Data" in text


def test_bodies_unknown_absent_or_never_tracked(rig):
    make_streamer, make_source = rig
    streamer = make_streamer(bodies={"amigo1": 1, "amigo2": 2}, stream=False)
    streamer.set_tracked("amigo2", False)
    source = make_source("amigo1", "amigo2", "ghost", "7", command_port=streamer.command_port,
                         multicast=False)
    streamer.resume_stream()
    wait_for(lambda: source.status()["frames_delivered"] >= 10, what="frames")
    status = source.status()
    assert status["rigid_body_ids_seen"] == [1, 2]
    assert status["body_tracking"]["amigo2"]["tracked"] == 0
    assert status["body_tracking"]["amigo1"]["untracked"] == 0
    text = _one_paragraph(source.describe_failure())
    assert "['ghost'] are not in Motive's model definitions" in text
    assert "'7' (streaming id 7) is in no frame" in text
    assert "'amigo2' (id 2) is streamed but never tracked" in text
    assert "'amigo1' (" not in text  # tracked: not a problem


def test_a_healthy_stream_says_so(rig):
    make_streamer, make_source = rig
    streamer = make_streamer()
    source = make_source(command_port=streamer.command_port, multicast=False)
    wait_for(lambda: source.status()["frames_delivered"] >= 5, what="frames")
    assert source.describe_failure().endswith("Poses are arriving.")
    status = source.status()
    assert status["decoded"]["frame"] >= 5 and status["datagrams_received"] >= status["datagrams_decoded"]
