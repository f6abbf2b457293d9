"""The NatNet source against the Motive-like streamer over real UDP on 127.0.0.1.

Ports are ephemeral (bound to 0), so tests can run in parallel; every wait is
bounded; the conftest guard fails a test that leaves a thread running.
"""

from __future__ import annotations

import math
import socket
import struct
import threading

import pytest
from fleetctl_adapters.natnet import NatNetPoseSource
from fleetctl_adapters.natnet.client import NatNetClient
from natnet_helpers import (
    V3,
    V3_DEV,
    fake_context,
    require_loopback_multicast,
    wait_for,
)

from fleetctl import EMPTY_FRAME, PoseSourceError
from tools.natnet_streamer import BodyState, FrameContent, NatNetStreamer, encode_frame

BODIES = {"amigo1": 1, "amigo2": 2, "amigo3": 3}
FREQ = 10_000_000  # streamer tick rate, Hz


@pytest.fixture
def rig():
    """make_streamer(...) and make_source(streamer, *robot_bodies, **settings); all closed after."""
    made: list = []

    def make_streamer(bodies=BODIES, feed=None, stream=True, **kw):
        streamer = NatNetStreamer(bodies, feed, clock_frequency=FREQ, **kw).start(stream=stream)
        made.append(streamer)
        return streamer

    def make_source(streamer, *bodies, start=True, **settings):
        cfg = {"server": "127.0.0.1", "command_port": streamer.command_port,
               "local_address": "127.0.0.1", "connect_timeout_s": 2.0, "stale_timeout_s": 0.25,
               "multicast": streamer.multicast, "keepalive_interval_s": 0.1} | settings
        source = NatNetPoseSource(cfg, fake_context(*bodies))
        made.insert(0, source)
        if start:
            source.start()
        return source

    yield make_streamer, make_source
    for thing in made:
        thing.close()


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


class Recorder:
    """A pose feed that hands out a new pose per call, and a frame listener."""

    def __init__(self) -> None:
        self.calls = 0
        self.frames: list = []
        self.lock = threading.Lock()

    def feed(self) -> dict[str, tuple[float, float, float]]:
        k = self.calls
        self.calls += 1
        return {"amigo1": (0.001 * k, -0.5, math.remainder(0.01 * k, 2 * math.pi)),
                "amigo2": (1.0, 0.002 * k, -1.0), "amigo3": (-1.0, -1.0, 0.5)}

    def listen(self, frame) -> None:
        with self.lock:
            self.frames.append(frame)


def _check_every_frame(streamer: NatNetStreamer, source: NatNetPoseSource, rec: Recorder) -> None:
    """Every sent frame was delivered, in order, with its poses and a sound capture time."""
    sent = list(streamer.sent)
    assert len(sent) >= 60
    frames = rec.frames[:len(sent)]
    assert [f.frame_number for f in frames] == [s.frame_number for s in sent]
    assert [f.frame_number for f in frames] == list(range(sent[0].frame_number,
                                                          sent[0].frame_number + len(sent)))
    for frame, s in zip(frames, sent):
        (b1, b2, b3) = s.bodies
        got = frame.bodies
        assert set(got) == {"amigo1", "amigo2", "amigo3"}
        # the wire carries float32: the positions arrive as the float32 of what was fed
        assert got["amigo1"].x == _f32(b1.position[0]) and got["amigo1"].y == -_f32(b1.position[2])
        assert got["amigo2"].y == -_f32(b2.position[2])
        assert got["amigo3"].theta == pytest.approx(0.5, abs=1e-6)
        assert all(p.valid for p in got.values())
        # capture = mid-exposure + (offset estimate), and the estimate lies between the
        # true offset and the true offset plus this frame's own delay (one tick of rounding)
        tick = 10**9 // FREQ + 1
        assert -tick <= frame.capture_ns - s.mid_ns <= (frame.receive_ns - s.send_ns) + tick
        assert frame.latency["camera"] == pytest.approx(streamer.camera_latency_s, abs=1 / FREQ)
        assert frame.latency["motive"] >= 0 and frame.latency["transit"] >= 0
        assert frame.receive_ns - frame.capture_ns >= \
            (frame.latency["camera"] + frame.latency["motive"]) * 1e9 - tick
    captures = [f.capture_ns for f in frames]
    assert captures == sorted(captures)
    status = source.status()
    assert status["dropped"] == 0 and status["reordered"] == 0
    assert status["errors_total"] == 0


@pytest.mark.parametrize("version", ["3.0", "4.1"])
def test_unicast_120_hz_every_frame_delivered(rig, version):
    make_streamer, make_source = rig
    rec = Recorder()
    streamer = make_streamer(feed=rec.feed, version=version, rate_hz=120.0, stream=False)
    source = make_source(streamer, "amigo1", "amigo2", "amigo3", multicast=False)
    source.add_listener(rec.listen)
    streamer.resume_stream()  # only now: every frame sent has a listener
    wait_for(lambda: len(rec.frames) >= 72, what="72 frames")
    streamer.stop_stream()
    wait_for(lambda: len(rec.frames) == len(streamer.sent), what="the last frames")
    _check_every_frame(streamer, source, rec)
    assert source.status()["transport"] == "unicast"
    assert source.status()["server"]["natnet_version"] == f"{version}.0.0"
    assert 10 in streamer.requests  # keep-alives


@pytest.mark.parametrize("version", ["3.0", "4.2"])
def test_multicast_120_hz_every_frame_delivered(rig, version):
    require_loopback_multicast()
    make_streamer, make_source = rig
    rec = Recorder()
    streamer = make_streamer(feed=rec.feed, version=version, multicast=True, stream=False)
    source = make_source(streamer, "amigo1", "amigo2", "amigo3", multicast=None)  # as the server says
    source.add_listener(rec.listen)
    streamer.resume_stream()  # only now: the group has been joined
    wait_for(lambda: len(rec.frames) >= 72, what="72 frames")
    streamer.stop_stream()
    wait_for(lambda: len(rec.frames) == len(streamer.sent), what="the last frames")
    _check_every_frame(streamer, source, rec)
    status = source.status()
    assert status["transport"] == "multicast" and status["data_port"] == streamer.data_port


def test_multicast_2x_needs_group_and_port_from_config(rig):
    require_loopback_multicast()
    make_streamer, make_source = rig
    streamer = make_streamer(version="2.9", multicast=True)
    source = make_source(streamer, "amigo1", multicast=True, data_port=streamer.data_port,
                         multicast_group=streamer.group)
    wait_for(lambda: source.latest().frame_number > 5, what="2.9 frames")
    frame = source.latest()
    assert frame.bodies["amigo1"].valid and frame.latency == {}
    assert frame.capture_ns <= frame.receive_ns


def test_killing_the_streamer_makes_the_stream_stale(rig):
    make_streamer, make_source = rig
    streamer = make_streamer()
    source = make_source(streamer, "amigo1", stale_timeout_s=0.2)
    wait_for(lambda: source.latest().frame_number > 3, what="frames")
    assert source.status()["stale"] is False
    streamer.kill()
    wait_for(lambda: source.status()["stale"], what="a stale stream")
    status = source.status()
    assert status["last_frame_age_s"] > 0.2
    last = source.latest().frame_number
    assert source.latest().frame_number == last  # nothing new arrives


def test_untracked_and_absent_bodies(rig):
    make_streamer, make_source = rig
    streamer = make_streamer()
    source = make_source(streamer, "amigo1", "amigo2", "amigo3")
    wait_for(lambda: "amigo2" in source.latest().bodies, what="amigo2")
    streamer.set_tracked("amigo2", False)
    streamer.set_present("amigo3", False)
    n = streamer.frames_sent
    wait_for(lambda: source.latest().frame_number > n + 2, what="frames after the change")
    frame = source.latest()
    assert frame.bodies["amigo1"].valid
    assert frame.bodies["amigo2"].valid is False and math.isnan(frame.bodies["amigo2"].x)
    assert "amigo3" not in frame.bodies
    # the streamer did send a non-zero pose for the lost body, as Motive does
    assert any(streamer.sent[-1].bodies[1].position) and not streamer.sent[-1].bodies[1].tracked


def test_bodies_by_name_by_id_digits_and_robot_id(rig):
    make_streamer, make_source = rig
    streamer = make_streamer({"7": 3, "amigo": 7, "R3": 9, "other": 12})
    # robot 1: a body named "7" (id 3) wins over id 7; robot 2: "12" has no such name -> id 12;
    # robot 3: no body given -> its robot id "R3"; robot 4: an unknown name
    source = make_source(streamer, "7", "12", None, "nobody")
    wait_for(lambda: len(source.latest().bodies) == 3, what="three bodies")
    assert source.status()["bodies"] == {"7": 3, "12": 12, "R3": 9}
    assert source.status()["unresolved_bodies"] == ["nobody"]
    sent = {b.id: b for b in streamer.sent[-1].bodies}
    frame = source.latest()
    assert frame.bodies["7"].x == sent[3].position[0]
    assert frame.bodies["12"].x == sent[12].position[0]


def _raw_frame(version: str, number: int, bodies=(BodyState(1, (0.5, 0.0, -0.25), (0, 0, 0, 1)),),
               params: int = 0, ticks: int = 10**9) -> bytes:
    return encode_frame(version, FrameContent(number, bodies, mid_exposure=ticks,
                                              data_received=ticks + 10, transmit=ticks + 20,
                                              params=params))


def test_bad_datagrams_are_counted_and_the_stream_goes_on(rig):
    make_streamer, make_source = rig
    streamer = make_streamer()
    source = make_source(streamer, "amigo1")
    wait_for(lambda: source.latest().frame_number > 2, what="frames")
    good = _raw_frame("3.0", 10**6)
    for bad in (good[:50], good + b"\0", struct.pack("<HH", 300, 0), b"\x07\x00",
                _raw_frame("2.9", 10**6), b"\x07\x00\x10\x00" + b"\xff" * 16):
        streamer.send_raw(bad)
    wait_for(lambda: source.status()["errors_total"] == 6, what="six counted errors")
    errors = source.status()["errors"]
    assert errors["truncated"] >= 1 and errors["oversized"] == 1 and errors["unknown_id"] == 1
    assert errors["garbage"] >= 1
    n = source.latest().frame_number
    wait_for(lambda: source.latest().frame_number > n + 2, what="frames after the bad ones")
    assert source.status()["last_error"]


def test_drops_and_reorders_are_counted_and_old_frames_never_delivered(rig):
    make_streamer, make_source = rig
    streamer = make_streamer(stream=False)
    source = make_source(streamer, "1")
    assert source.latest() is EMPTY_FRAME
    frames = []
    source.add_listener(frames.append)
    for number in (100, 101, 105, 103, 105, 106):
        streamer.send_raw(_raw_frame("3.0", number, ticks=10**9 + number * 83_333))
    wait_for(lambda: source.status()["frames_received"] == 6, what="six frames")
    assert [f.frame_number for f in frames] == [100, 101, 105, 106]
    status = source.status()
    assert (status["dropped"], status["reordered"], status["duplicates"]) == (3, 1, 1)
    assert source.latest().frame_number == 106


def test_real_captured_frames_through_the_source(rig):
    """Real Motive frames sent as they were captured: 3.0 tracked, 2.10 untracked."""
    make_streamer, make_source = rig
    streamer = make_streamer({"RaceQuad": 2}, version="3.0", stream=False)
    streamer.clock_frequency = 3_312_787  # the captured server's clock, reported in server info
    source = make_source(streamer, "RaceQuad")
    streamer.send_raw((V3 / "mocapframe_packet_v3.bin").read_bytes())
    wait_for(lambda: source.latest().frame_number == 162734, what="frame 162734")
    frame = source.latest()
    pose = frame.bodies["RaceQuad"]
    assert pose.valid and (pose.x, pose.y) == pytest.approx((0.174447, 0.734304), abs=1e-6)
    assert frame.latency["camera"] == pytest.approx((1416497745808 - 1416497730518) / 3_312_787)
    assert frame.latency["motive"] == pytest.approx((1416497748722 - 1416497745808) / 3_312_787)
    # capture = receive - (transmit - mid-exposure) / f for the first (only) frame
    assert frame.receive_ns - frame.capture_ns == pytest.approx(
        (1416497748722 - 1416497730518) / 3_312_787 * 1e9, abs=2)

    old = make_streamer({"RigidBody 1": 1}, version="2.10", stream=False)
    src2 = make_source(old, "RigidBody 1")
    old.send_raw((V3_DEV / "mocapframe_packet_v2.bin").read_bytes())
    wait_for(lambda: src2.latest().frame_number == 109238, what="frame 109238")
    assert src2.latest().bodies["RigidBody 1"].valid is False


def test_model_definitions_are_fetched_again_when_motive_says_so(rig):
    make_streamer, make_source = rig
    streamer = make_streamer({"amigo1": 1}, stream=False)
    source = make_source(streamer, "amigo1", "newbot")
    assert source.status()["unresolved_bodies"] == ["newbot"]
    requests = streamer.requests.count(4)
    streamer.bodies["newbot"] = 5  # a body added in Motive...
    streamer.send_raw(_raw_frame("3.0", 50, params=0x02))  # ...announced by frame params 0x02
    wait_for(lambda: streamer.requests.count(4) > requests, what="a model-definition request")
    wait_for(lambda: source.status()["bodies"].get("newbot") == 5, what="newbot resolved")
    # an id missing from the model definitions also triggers a request (rate-limited)
    streamer.bodies["late"] = 6
    streamer.send_raw(_raw_frame("3.0", 51, bodies=(BodyState(6, (0, 0, 0), (0, 0, 0, 1)),)))
    wait_for(lambda: source.status()["unknown_bodies"] >= 1, what="an unknown id")
    wait_for(lambda: source.model_definitions.names_by_id().get(6) == "late",
             what="fresh model definitions")


def test_unicast_keepalive_keeps_the_stream_and_close_says_goodbye(rig):
    make_streamer, make_source = rig
    streamer = make_streamer(unicast_timeout_s=0.4)
    source = make_source(streamer, "amigo1", keepalive_interval_s=0.1)
    wait_for(lambda: source.latest().frame_number > 2, what="frames")
    threading.Event().wait(0.8)  # twice the server's patience
    assert len(streamer.clients) == 1  # the keep-alives kept us connected
    n = source.latest().frame_number
    wait_for(lambda: source.latest().frame_number > n + 5, what="frames after the wait")
    source.close()
    wait_for(lambda: not streamer.clients, what="NAT_DISCONNECT")


def test_no_server_is_a_pose_source_error(rig):
    _, make_source = rig
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    try:
        fake = type("S", (), {"command_port": silent.getsockname()[1], "multicast": False})()
        source = make_source(fake, "amigo1", start=False, connect_timeout_s=0.3)
        with pytest.raises(PoseSourceError, match="no NAT_SERVERINFO"):
            source.start()
        assert silent.recv(1024)[:2] == b"\x00\x00"  # it did send NAT_CONNECT
    finally:
        silent.close()


def test_configured_version_when_the_server_cannot_be_asked(rig):
    require_loopback_multicast()
    make_streamer, make_source = rig
    streamer = make_streamer(version="4.1", multicast=True)
    source = make_source(streamer, "2", handshake=False, natnet_version="4.1",
                         clock_frequency_hz=FREQ, multicast=True, data_port=streamer.data_port,
                         multicast_group=streamer.group)
    wait_for(lambda: source.latest().frame_number > 3, what="frames without a handshake")
    assert 0 not in streamer.requests  # never asked
    assert source.latest().bodies["2"].valid
    assert source.status()["natnet_version"] == "4.1.0.0" and source.status()["server"] is None


def test_socket_errors_at_start_become_pose_source_errors(rig, monkeypatch):
    _, make_source = rig

    def refuse(self, *args):
        raise OSError(98, "Address already in use")

    monkeypatch.setattr(NatNetClient, "open_command", refuse)
    fake = type("S", (), {"command_port": 1, "multicast": False})()
    source = make_source(fake, "amigo1", start=False)
    with pytest.raises(PoseSourceError) as err:
        source.start()
    assert isinstance(err.value.__cause__, OSError)


def test_through_the_core_registry_and_config_loader(rig):
    """As the runtime opens it: entry point, Settings validated by the config
    loader, the real Fleet in the context; frames keyed by each robot's body."""
    from pathlib import Path

    import yaml

    from fleetctl import AdapterContext, MonotonicClock
    from fleetctl.config import parse_fleet
    from fleetctl.registry import POSE_SOURCE_GROUP, load_adapter, validate_settings

    make_streamer, _ = rig
    streamer = make_streamer({f"amigo{k}": k for k in range(1, 5)}, version="4.2")
    data = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "lab4.yaml").read_text())
    data["pose_source"] = {"kind": "natnet", "settings": {
        "server": "127.0.0.1", "command_port": streamer.command_port,
        "local_address": "127.0.0.1", "multicast": False}}
    fleet, _ = parse_fleet(yaml.safe_dump(data, sort_keys=False), "lab.yaml")
    cls = load_adapter(POSE_SOURCE_GROUP, "natnet")
    assert cls is NatNetPoseSource
    settings = validate_settings(cls, fleet.pose_source.settings)
    assert isinstance(settings, NatNetPoseSource.Settings)
    with cls(settings, AdapterContext(fleet=fleet, clock=MonotonicClock())) as source:
        keys = {r.body_key for r in fleet.robots}
        wait_for(lambda: set(source.latest().bodies) == keys, what="every robot's body")
        assert all(p.valid for p in source.latest().bodies.values())
