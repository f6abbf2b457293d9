"""The fake lab as a rehearsal tool: its commands seen from the wire (a NatNet pose
source on the stream, raw ARIA clients on the robots), its control port, its
script, and the command line. Real sockets on 127.0.0.1, free ports, bounded waits.
"""

from __future__ import annotations

import math
import os
import selectors
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from fleetctl_adapters.natnet import NatNetPoseSource
from natnet_helpers import fake_context, wait_for
from test_emulator_faults import RawClient, command

from tools.fakelab import END_OF_REPLY, HELP, FakeLab

ROOT = Path(__file__).resolve().parents[1]
LAB4 = yaml.safe_load((ROOT / "config" / "lab4.yaml").read_text())
BODIES = [r["body"] for r in LAB4["robots"]]


@pytest.fixture
def lab():
    made: list = []

    def make(**kw) -> FakeLab:
        lab = FakeLab(LAB4, command_port=0, base_port=0, **kw).start()
        made.append(lab)
        return lab

    yield make
    for thing in made:
        thing.close()


@pytest.fixture
def source():
    made: list = []

    def make(lab: FakeLab) -> NatNetPoseSource:
        s = NatNetPoseSource({"server": "127.0.0.1", "command_port": lab.streamer.command_port,
                              "local_address": "127.0.0.1", "multicast": False,
                              "stale_timeout_s": 0.25, "keepalive_interval_s": 0.1},
                             fake_context(*BODIES))
        made.append(s)
        s.start()
        return s

    yield make
    for s in made:
        s.close()


@pytest.fixture
def clients():
    made: list = []

    def make(port: int) -> RawClient:
        c = RawClient(port)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def _valid(src: NatNetPoseSource, body: str) -> bool | None:
    pose = src.latest().bodies.get(body)
    return None if pose is None else pose.valid


def test_help_lists_every_command(lab):
    fl = lab()
    reply = fl.command("help")
    assert reply == HELP
    for verb in ("status", "pose", "hide", "show", "stream off", "drop", "restore",
                 "corrupt", "reset", "clear", "sleep", "help", "quit"):
        assert f"\n  {verb}" in reply
    assert "stream off | stream on" in reply
    assert fl.command("frobnicate").startswith("error: unknown command")
    assert fl.command("hide R9").startswith("error: no robot 'R9'")
    assert fl.command("corrupt R1 soon").startswith("error:")


def test_hide_show_and_the_stream_seen_by_a_natnet_client(lab, source):
    fl = lab()
    src = source(fl)
    wait_for(lambda: all(_valid(src, b) for b in BODIES), what="all four bodies tracked")
    assert fl.command("hide R1") == "ok"
    wait_for(lambda: _valid(src, "amigo1") is False, what="amigo1 untracked")
    assert _valid(src, "amigo2") is True
    assert fl.command("hide amigo2 absent") == "ok"  # by body name
    wait_for(lambda: _valid(src, "amigo2") is None, what="amigo2 out of the frames")
    assert "amigo1 (untracked)" in fl.command("status") and "amigo2 (absent)" in fl.command("status")
    fl.command("show all")
    wait_for(lambda: _valid(src, "amigo1") and _valid(src, "amigo2"), what="both tracked again")

    assert fl.command("stream off") == "ok"
    wait_for(lambda: src.status()["stale"], what="the stream to go stale")
    n = src.latest().frame_number
    assert fl.command("stream on") == "ok"
    wait_for(lambda: src.latest().frame_number > n and not src.status()["stale"], what="frames again")


def test_drop_corrupt_and_reset_seen_by_aria_clients(lab, clients):
    fl = lab()
    r1, r2 = fl.robots["R1"], fl.robots["R2"]
    c1 = clients(r1.port)
    c1.open_session()
    assert fl.command("drop 1") == "ok"  # by number: the TCP connection closes...
    wait_for(lambda: (c1.pump(), c1.closed)[1], what="R1's connection closed")
    clients(r1.port).open_session()  # ...and a new client gets straight back in

    c2 = clients(r2.port)
    c2.open_session()
    assert fl.command("drop R2 0.5") == "ok"
    wait_for(lambda: (c2.pump(), c2.closed)[1], what="R2's connection closed")
    refused = clients(r2.port)
    wait_for(lambda: (refused.pump(), refused.closed)[1], what="R2 refusing for a while")
    assert fl.command("restore R2") == "ok"
    c2 = clients(r2.port)
    c2.open_session()

    before = len(c2.frames())
    t0 = time.monotonic()
    assert fl.command("corrupt R2 0.4 header,length") == "ok"
    wait_for(lambda: time.monotonic() > t0 + 0.5 and len(c2.frames()) >= before + 3,
             what="clean SIPs after the corruption window")
    hit = r2.frames_corrupted
    # 0.4 s of 10 Hz SIPs (fewer if the host stalls the robot); a parser that hunts for FA FB
    # and checks the sum finds none of them
    assert 1 <= hit <= 5 and len(c2.frames()) <= r2.sips_sent - hit + 8  # + the handshake replies

    # a run moved R2, then stopped half way: reset carries it back to its start pose
    start = fl.fleet.start_pose("R2")
    c2.send(command(4, 1))
    c2.send(command(11, 300))
    wait_for(lambda: math.dist(r2.true_pose()[:2], start[:2]) > 0.05, what="R2 to move")
    assert fl.command("reset") == "ok"
    assert r2.true_pose() == pytest.approx(start, abs=1e-9) and r2.velocity() == (0.0, 0.0)
    assert "R2: pose" in fl.command("pose R2")


def _ask(conn: socket.socket, text: str, timeout: float = 3.0) -> str:
    conn.sendall(text.encode() + b"\n")
    data, deadline = b"", time.monotonic() + timeout
    end = f"{END_OF_REPLY}\n".encode()
    while not (data == end or data.endswith(b"\n" + end)):
        conn.settimeout(max(0.01, deadline - time.monotonic()))
        chunk = conn.recv(4096)
        assert chunk, f"control port closed after {data!r}"
        data += chunk
    return data[: -len(end)].decode().rstrip("\n")


def test_control_port_takes_the_same_commands(lab, source):
    fl = lab(control_port=0)
    src = source(fl)
    with socket.create_connection(("127.0.0.1", fl.control_port), timeout=3) as a, \
            socket.create_connection(("127.0.0.1", fl.control_port), timeout=3) as b:
        assert _ask(a, "help") == HELP
        assert _ask(b, "hide R3") == "ok"  # a second terminal at the same time
        wait_for(lambda: _valid(src, "amigo3") is False, what="amigo3 untracked")
        assert _ask(a, "nonsense").startswith("error:")
        assert _ask(a, "quit") == "bye"  # hangs up this connection only
        a.settimeout(2)
        assert a.recv(10) == b""
        assert _ask(b, "show R3") == "ok"
    assert not fl.quit_requested.is_set()
    wait_for(lambda: _valid(src, "amigo3") is True, what="amigo3 tracked again")


def test_script_runs_at_start(lab, tmp_path):
    script = tmp_path / "rehearsal.txt"
    script.write_text("# occlusion, then Motive stops streaming\nhide R4\nsleep 0.05\nstream off\n")
    out: list[str] = []
    fl = lab(script=script, output=out.append)
    wait_for(lambda: not fl.streamer.streaming and len(out) == 3, what="the script to stop the stream")
    assert fl.streamer.is_hidden("amigo4") == "untracked"
    assert out[0] == "script> hide R4\nok" and out[2] == "script> stream off\nok"


def test_mocap_options_reach_the_stream(lab, source):
    fl = lab(mocap={"position_noise_m": 0.01, "loss": 0.2, "seed": 3})
    src = source(fl)
    xs = set()

    def noisy() -> bool:
        pose = src.latest().bodies.get("amigo1")
        if pose is not None:
            xs.add(pose.x)
        return len(xs) >= 5

    wait_for(noisy, what="five different x of a robot at rest")
    assert max(xs) - min(xs) < 0.1
    wait_for(lambda: src.status()["dropped"] > 0 and fl.streamer.frames_lost > 0, what="lost frames")


def _read_until(proc: subprocess.Popen, needle: str, timeout: float = 300.0) -> str:
    """Read the child's stdout until ``needle`` appears (a ceiling: a loaded host is slow,
    not wrong; starting Python and the fake lab took over 10 s on one)."""
    out = ""
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout
        while needle not in out:
            left = deadline - time.monotonic()
            assert left > 0, f"no {needle!r} in {out!r}"
            if sel.select(left):
                chunk = os.read(proc.stdout.fileno(), 65536).decode()
                assert chunk, f"fake lab exited: {out!r}"
                out += chunk
    return out


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    return env


def test_the_command_line_console(tmp_path):
    written = tmp_path / "lab.yaml"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.fakelab", "--fleet", "config/lab4.yaml", "--base-port", "0",
         "--command-port", "0", "--write-fleet", str(written), "--noise-position", "0.002"],
        cwd=ROOT, env=_env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert "fake lab up: NatNet on 127.0.0.1:" in _read_until(proc, "fake lab up")
        assert len(yaml.safe_load(written.read_text())["robots"]) == 4
        proc.stdin.write(b"help\n")
        proc.stdin.flush()
        assert "reset [ROBOT]" in _read_until(proc, "quit")
        proc.stdin.write(b"hide R1\nstatus\n")
        proc.stdin.flush()
        assert "amigo1 (untracked)" in _read_until(proc, "R4:")
        proc.stdin.write(b"quit\n")
        proc.stdin.flush()
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        for stream in (proc.stdin, proc.stdout, proc.stderr):
            stream.close()


@pytest.mark.parametrize("module, expected", [
    ("tools.fakelab", ["--noise-position M", "--noise-heading RAD", "--latency S", "--loss P",
                       "--occlusion-rate PER_S", "--control-port PORT", "--script FILE",
                       "corrupt ROBOT SECONDS [WHERE]", "reset [ROBOT]", "(ARIA over\nTCP)"]),
    ("tools.amigobot_emulator", ["then type ``help`` for the fault console", "corrupt i P [N] [WHERE]"]),
    ("tools.natnet_streamer", ["Time model:", "--loop FRAMES", "--loss P"]),
])
def test_full_help_text(module, expected):
    out = subprocess.run([sys.executable, "-m", module, "--help"], cwd=ROOT, env=_env(),
                         capture_output=True, text=True, timeout=30, check=False)
    assert out.returncode == 0, out.stderr
    for text in expected:
        assert text in out.stdout
