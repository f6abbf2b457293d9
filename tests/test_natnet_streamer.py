"""The Motive-like streamer: its encoder against real captures and the byte
tables, its command channel, and its command line."""

from __future__ import annotations

import math
import select
import socket
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from fleetctl_adapters.natnet import (
    PlanarMapping,
    decode_frame,
    decode_model_definitions,
    decode_server_info,
)
from natnet_helpers import V3, real_v3_content, wait_for

from tools import natnet_streamer
from tools.natnet_streamer import (
    BodyState,
    FrameContent,
    NatNetStreamer,
    encode_frame,
    encode_model_definitions,
    encode_server_info,
    planar_to_mocap,
)

ROOT = Path(__file__).resolve().parents[1]
VERSIONS = ["2.5", "2.6", "2.7", "2.9", "2.10", "2.11", "3.0", "3.1", "4.0", "4.1", "4.2"]


def test_encoder_rebuilds_the_real_3_0_frame_byte_for_byte():
    c = real_v3_content()
    (rb,) = c["bodies"]
    content = FrameContent(
        frame_number=c["frame_number"],
        bodies=[BodyState(rb["id"], rb["pos"], rb["quat"], rb["error"], rb["params"] == 1)],
        other_markers=c["other_markers"],
        labeled_markers=[(m["id"], m["pos"], m["size"], m["params"], m["residual"])
                         for m in c["labeled"]],
        timestamp=c["timestamp"], mid_exposure=c["mid"], data_received=c["received"],
        transmit=c["transmit"],
    )
    assert encode_frame("3.0", content) == (V3 / "mocapframe_packet_v3.bin").read_bytes()


def test_encoder_server_info_matches_the_real_one_but_for_the_junk_after_the_name():
    real = (V3 / "serverinfo_packet_v3.bin").read_bytes()
    ours = encode_server_info("3.0", app_version=(2, 1, 0, 0), clock_frequency=3312787,
                              data_port=1511, multicast=True, group="239.255.42.99")
    assert len(ours) == len(real) == 283
    assert ours[:4 + 7] == real[:4 + 7]  # header, "Motive\0"
    assert ours[4 + 256:] == real[4 + 256:]  # versions, clock, port, multicast, group
    assert len(encode_server_info("2.10")) == 268  # 264-byte payload before 3.0


@pytest.mark.parametrize("version", VERSIONS)
def test_encoded_frames_have_the_documented_size_and_decode(version):
    bodies = [BodyState(1, (0.5, 0.25, -1.0), (0.0, 0.5, 0.0, 0.75)),
              BodyState(2, (1.5, 0.0, 2.0), (0.0, 0.0, 0.0, 1.0), 0.0, False)]
    packet = encode_frame(version, FrameContent(7, bodies, timestamp=1.5, mid_exposure=100,
                                                data_received=200, transmit=300, params=1))
    major, minor = map(int, version.split("."))
    if (major, minor) >= (3, 0):  # §3.6: 78 + 38 B (+ 44 in 4.1+) with no other content
        assert len(packet) - 4 == 78 + 38 * 2 + (44 if (major, minor) >= (4, 1) else 0)
    frame = decode_frame(packet, (major, minor))
    assert [(b.id, b.position) for b in frame.rigid_bodies] == [(1, (0.5, 0.25, -1.0)),
                                                                 (2, (1.5, 0.0, 2.0))]
    if (major, minor) >= (2, 6):
        assert [b.tracking_valid for b in frame.rigid_bodies] == [True, False]
    if (major, minor) >= (3, 0):
        assert (frame.mid_exposure_ticks, frame.transmit_ticks) == (100, 300)


@pytest.mark.parametrize("version", VERSIONS)
def test_encoded_model_definitions_decode(version):
    packet = encode_model_definitions(version, [("amigo1", 1), ("amigo2", 22)])
    major, minor = map(int, version.split("."))
    defs = decode_model_definitions(packet, (major, minor))
    assert defs.complete and defs.names_by_id() == {1: "amigo1", 22: "amigo2"}
    assert (defs.rigid_bodies[0].rotation is not None) == ((major, minor) >= (4, 2))


@pytest.mark.parametrize("up", ["y", "z"])
@pytest.mark.parametrize("theta", [0.0, 1.0, -2.5, math.pi / 2])
def test_planar_feed_round_trip(up, theta):
    pose = planar_to_mocap(0.7, -0.3, theta, up_axis=up, height=0.2)
    x, y, th = PlanarMapping(up)(pose.position, pose.orientation)
    assert (x, y) == pytest.approx((0.7, -0.3))
    assert math.remainder(th - theta, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)


def _ask(port: int, msg_id: int, payload: bytes = b"") -> bytes:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.sendto(struct.pack("<HH", msg_id, len(payload)) + payload, ("127.0.0.1", port))
        assert select.select([s], [], [], 2.0)[0], "no reply"
        return s.recv(65536)


def test_command_channel_answers_like_motive():
    with NatNetStreamer({"amigo1": 1}, version="4.1", rate_hz=50).start(stream=False) as st:
        info = decode_server_info(_ask(st.command_port, 0))
        assert (info.app_name, info.natnet_version[:2], info.is_multicast) == ("Motive", (4, 1), False)
        assert info.clock_frequency == st.clock_frequency and info.data_port == st.data_port
        assert decode_server_info(_ask(st.command_port, 14)).app_name == "Motive"  # discovery
        defs = decode_model_definitions(_ask(st.command_port, 4), (4, 1))
        assert defs.names_by_id() == {1: "amigo1"}
        rate = _ask(st.command_port, 2, b"FrameRate\0")
        assert struct.unpack_from("<HHf", rate) == (3, 4, 50.0)
        bits = _ask(st.command_port, 2, b"Bitstream\0")
        assert bits[:2] == b"\x03\x00" and bits[4:].rstrip(b"\0") == b"Bitstream,4.1"
        assert _ask(st.command_port, 2, b"NoSuchCommand\0")[:4] == b"\x64\x00\x00\x00"  # id 100
        echo = _ask(st.command_port, 12, struct.pack("<Q", 278554190))
        assert struct.unpack_from("<HHQ", echo) == (13, 16, 278554190)
        assert struct.unpack_from("<Q", echo, 12)[0] > 0


def test_unicast_frames_go_to_the_connected_client_and_skipped_numbers_are_lost():
    with NatNetStreamer({"amigo1": 1}, rate_hz=200).start() as st, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.sendto(struct.pack("<HH", 0, 0), ("127.0.0.1", st.command_port))
        numbers = []
        while len(numbers) < 6:
            assert select.select([s], [], [], 2.0)[0], "no frame"
            data = s.recv(65536)
            if data[:2] == b"\x07\x00":
                numbers.append(decode_frame(data, (3, 0)).frame_number)
                if len(numbers) == 3:
                    st.skip_frames(10)
        assert numbers[1] == numbers[0] + 1
        assert any(b - a == 11 for a, b in zip(numbers, numbers[1:]))


def test_a_failing_feed_does_not_stop_the_stream():
    calls = []

    def feed():
        calls.append(1)
        if len(calls) % 2:
            raise RuntimeError("emulator hiccup")
        return {"amigo1": (0.0, 0.0, 0.0)}

    with NatNetStreamer({"amigo1": 1}, feed, rate_hz=200).start() as st:
        wait_for(lambda: st.frames_sent >= 3 and st.feed_errors >= 3, what="frames despite errors")


def test_main_runs_for_a_duration():
    assert natnet_streamer.main(["--command-port", "0", "--data-port", "0", "--version", "4.2",
                                 "--duration", "0.2", "--body", "a:1", "--untracked", "a"]) == 0


def test_runnable_as_a_module_from_the_project_root():
    out = subprocess.run([sys.executable, "-m", "tools.natnet_streamer", "--help"], cwd=ROOT,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "--version" in out.stdout and "--multicast" in out.stdout
