"""The live view: a real Foxglove WebSocket client (``websockets``, protocol
``foxglove.sdk.v1``) on ``fleetctl run --dry-run --realtime --live``, served by the
recording's writer process: the run's own process encodes nothing."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import selectors
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import websockets
from click.testing import CliRunner
from protobuf_schema import Schema

from fleetctl.cli import main
from fleetctl.reasons import End, Ending
from fleetctl.cli.options import parse_address
from fleetctl.sinks.recorder import Recorder
from fleetctl.sinks.schemas import CHANNELS, FLEET_STATE_SCHEMA, JSON_CHANNELS, STATE_TOPIC, TF_TOPIC

ROOT = Path(__file__).resolve().parents[1]
FLEETCTL = str(Path(sys.executable).with_name("fleetctl"))
SUBPROTOCOL = "foxglove.sdk.v1"
RATE_HZ = 100.0  # config/sim8.yaml: /fleet/state is sent every tick


def _url_of(proc: subprocess.Popen, timeout_s: float = 30.0) -> str:
    """The server's address, from the line the run prints when it starts (bounded wait)."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stderr, selectors.EVENT_READ)
    seen = b""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if sel.select(timeout=0.2):
            chunk = os.read(proc.stderr.fileno(), 65536)
            if not chunk:
                break
            seen += chunk
            if m := re.search(rb"live view on (ws://[\d.]+:\d+)", seen):
                sel.close()
                return m.group(1).decode()
    sel.close()
    raise AssertionError(f"no live view address within {timeout_s} s: {seen.decode(errors='replace')[-2000:]}")


async def _watch(url: str, topics: tuple[str, ...], count: int,
                 give_up_s: float = 120.0) -> tuple[dict, dict[str, list]]:
    """Subscribe to ``topics``; their (receive time, log time, payload) until the first topic
    has ``count`` messages (``give_up_s`` only bounds a failure: a slow host takes longer)."""
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        advertised: dict = {}
        deadline = time.monotonic() + 10
        while set(CHANNELS) - set(advertised) and time.monotonic() < deadline:
            frame = await asyncio.wait_for(ws.recv(), timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(frame, str) and (msg := json.loads(frame))["op"] == "advertise":
                advertised |= {c["topic"]: c for c in msg["channels"]}
        wanted = {k: advertised[t] for k, t in enumerate(topics)}
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": k, "channelId": c["id"]} for k, c in wanted.items()]}))
        got: dict[str, list] = {t: [] for t in topics}
        end = time.monotonic() + give_up_s
        while len(got[topics[0]]) < count:
            frame = await asyncio.wait_for(ws.recv(), timeout=end - time.monotonic())
            if isinstance(frame, bytes) and frame[0] == 0x01:  # messageData
                sub, log_time = struct.unpack_from("<IQ", frame, 1)
                got[topics[sub]].append((time.monotonic(), log_time, frame[13:]))
        return advertised, got


@pytest.fixture
def live_run():
    cmd = [FLEETCTL, "run", "--dry-run", "--realtime", "--limits", "0.5", "2.0", "--duration", "30", "--no-record", "--live", "127.0.0.1:0"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
        proc.communicate(timeout=10)


def test_a_client_receives_every_tick_at_the_loop_rate(live_run):
    url = _url_of(live_run)
    advertised, got = asyncio.run(_watch(url, (STATE_TOPIC, TF_TOPIC), count=300))
    # the same channels as a recording, with their schemas
    assert {t: c["schemaName"] for t, c in advertised.items()} == CHANNELS
    for topic, c in advertised.items():
        expected = ("json", "jsonschema") if topic in JSON_CHANNELS else ("protobuf", "protobuf")
        assert (c["encoding"], c["schemaEncoding"]) == expected, topic
    state = advertised[STATE_TOPIC]
    states = [Schema(base64.b64decode(state["schema"])).decode(state["schemaName"], p) for _, _, p in got[STATE_TOPIC]]
    validator = jsonschema.Draft202012Validator(FLEET_STATE_SCHEMA)  # the documented shape
    for s in states[::10]:
        validator.validate(s)
    ticks = [s["tick"] for s in states]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # every tick, in order
    # each stamped with its tick's time on the loop's grid: the loop's rate, whatever the host's speed
    logged = np.array([t for _, t, _ in got[STATE_TOPIC]], dtype=np.int64)
    assert np.all(np.diff(logged) == round(1e9 / RATE_HZ))
    # the 3D view's transforms, decoded with the schema the server declared
    tf = advertised[TF_TOPIC]
    decoder = Schema(base64.b64decode(tf["schema"]))
    frames = [decoder.decode(tf["schemaName"], p) for _, _, p in got[TF_TOPIC]]
    spans = np.diff([t for _, t, _ in got[TF_TOPIC]])
    assert len(frames) >= 50 and np.all(spans == round(1e9 / 20))  # 20 Hz of the loop's clock
    assert [t["child_frame_id"] for t in frames[-1]["transforms"]] == [f"R{k}" for k in range(1, 9)]


def test_the_run_ends_normally_with_a_viewer_connected(live_run):
    url = _url_of(live_run)
    asyncio.run(_watch(url, (STATE_TOPIC,), count=50))
    live_run.send_signal(signal.SIGINT)
    assert live_run.wait(timeout=20) == 130


def test_nobody_watching_costs_no_message(short_records):
    info, records = short_records
    view = Recorder(None, live=("127.0.0.1", 0))  # no file: only what a viewer subscribes to is built
    view.on_start(info)
    for rec in records:
        view.on_tick(rec)
    view.on_stop(Ending(End.DURATION))
    assert view.port and view.finished and view.written == 0 and view.dropped == 0


def test_the_runs_process_of_a_recorded_live_run_loads_no_encoder_and_no_sdk():
    """The loop's process only packs: the encoders and the Foxglove SDK are the writer's."""
    code = ("import sys\n"
            "from fleetctl.config import load_fleet\n"
            "from fleetctl.session.run import run_fleet\n"
            "from fleetctl.sinks.recorder import Recorder\n"
            "r = Recorder(sys.argv[1], live=('127.0.0.1', 0))\n"
            "run_fleet(load_fleet('config/sim8.yaml'), duration_s=1.0, sinks=[r])\n"
            "print(r.written, r.port, sorted(m for m in sys.modules if m.split('.')[0] == 'foxglove'"
            " or m in ('fleetctl.sinks.channels', 'fleetctl.sinks.messages', 'fleetctl.sinks.writer')))\n")
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([sys.executable, "-c", code, f"{tmp}/live.mcap"], cwd=ROOT, capture_output=True,
                             text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    written, port, loaded = out.stdout.splitlines()[-1].split(" ", 2)  # after the log lines
    assert int(written) > 3 * 100 and int(port) > 0  # state, poses and timing of 100 ticks at least; served
    assert loaded.strip() == "[]"


@pytest.fixture(scope="module")
def short_records():
    from conftest import CONFIG

    from fleetctl.config import parse_fleet
    from fleetctl.session.run import run_fleet
    from fleetctl.sinks.base import Sink

    kept: dict = {"records": []}

    class Keep(Sink):
        def on_start(self, info):
            kept["info"] = info

        def on_tick(self, rec):
            kept["records"].append(rec)

    text = (CONFIG / "sim8.yaml").read_text()
    run_fleet(parse_fleet(text)[0], text, duration_s=0.3, sinks=[Keep()])
    return kept["info"], kept["records"]


@pytest.mark.parametrize("text, expected", [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
                                            ("[::1]:8765", ("::1", 8765)), (":8766", ("127.0.0.1", 8766))])
def test_addresses(text, expected):
    assert parse_address(text) == expected


@pytest.mark.parametrize("text", ["x", "host:", "70000", "1.2.3.4:-1"])
def test_a_bad_address_is_a_usage_error(text):
    out = CliRunner().invoke(main, ["run", "--dry-run", "--no-record", "--live", text])
    assert out.exit_code == 2 and "--live" in out.output
