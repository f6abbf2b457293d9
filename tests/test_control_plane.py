"""The operator's control plane on a real Zenoh session on loopback: a stop stops on any
payload, a resume only in its documented form, anything else is ignored and recorded."""

import threading
import time

import pytest
import yaml
import zenoh

from fleetctl.agents.net import free_loopback_port
from fleetctl.audit.recording import read_recording
from fleetctl.config import parse_fleet
from fleetctl.reasons import EXIT_INTERRUPTED, End, EventKind
from fleetctl.session.run import run_fleet
from fleetctl.sinks.base import Sink
from fleetctl.sinks.recorder import Recorder
from fleetctl.sinks.telemetry import (
    MAX_COMMAND_BYTES,
    parse_command,
    session_config,
    stop_reason,
)

IDS = ("R1", "R2")


class _Events(Sink):
    def __init__(self):
        self.events = []
        self.ticks = 0

    def on_tick(self, record):
        self.ticks += 1

    def on_event(self, event):
        self.events.append(event)
        if event.kind is EventKind.STOP:
            self.stopped_at = time.monotonic()  # every link has been told to stop


def _fleet(sim8_path, port):
    data = yaml.safe_load(sim8_path.read_text())
    data["telemetry"] = {"enabled": True, "listen": [f"tcp/127.0.0.1:{port}"]}
    data["limits"].update(v_max=0.5, w_max=2.0)  # a real-time run needs limits
    return parse_fleet(yaml.safe_dump(data))[0]


def _operator(fleet, port):
    return zenoh.open(session_config(fleet.telemetry.model_copy(update={"listen": [], "connect": [f"tcp/127.0.0.1:{port}"]})))


def test_a_stop_is_understood_whatever_its_payload():
    assert stop_reason(b"") == "no reason given"
    assert stop_reason(b"\xff\xfe\x00") == "<3 bytes, not UTF-8>"
    assert stop_reason(b"x" * (MAX_COMMAND_BYTES + 1)) == f"<{MAX_COMMAND_BYTES + 1} bytes>"
    assert stop_reason(b"bumper\x1b[2J") == "bumper?[2J"
    assert parse_command("p", "p/cmd/stop", b"\xff", IDS).kind == "stop"


@pytest.mark.parametrize("key, payload, kind, detail", [
    ("p/cmd/resume/R2", b"", "resume", ""),
    ("p/cmd/resume/R2", b"checked by Ana", "resume", ""),
    ("p/cmd/resume/R9", b"", "ignored", "unknown robot"),
    ("p/cmd/resume/R2", b"\xff\xfe", "ignored", "not UTF-8"),
    ("p/cmd/resume/R2", b"x" * (MAX_COMMAND_BYTES + 1), "ignored", "-byte payload"),
    ("p/cmd/resume", b"", "ignored", "unknown command"),
    ("p/cmd/stop/now", b"", "ignored", "unknown command"),
    ("p/cmd/reboot", b"\x00" * 10, "ignored", "10 bytes"),
])
def test_commands_other_than_stop_are_taken_only_in_their_documented_form(key, payload, kind, detail):
    cmd = parse_command("p", key, payload, IDS)
    assert cmd.kind == kind
    assert detail in cmd.detail


@pytest.mark.parametrize("payload", [b"\xff\xfe\xfd not utf-8", b"", b"\x00\xff" * (512 * 1024)],
                         ids=["binary", "empty", "1MB"])
def test_a_stop_with_any_payload_ends_a_realtime_run_within_200_ms(sim8_path, payload, tmp_path):
    port = free_loopback_port()
    fleet = _fleet(sim8_path, port)
    sink = _Events()
    operator = _operator(fleet, port)
    sent = {}
    states = []
    state_sub = operator.declare_subscriber(f"fleetctl/{fleet.name}/state", lambda sample: states.append(1))
    try:
        def when_running(loop):
            pass

        def put_stop_once_running():
            deadline = time.monotonic() + 20.0
            while not states and time.monotonic() < deadline:  # connected: the run's state reaches us
                time.sleep(0.005)
            # junk first: it must neither stop the run nor break the subscriber
            operator.put(f"fleetctl/{fleet.name}/cmd/reboot", b"\xff" * 64)
            operator.put(f"fleetctl/{fleet.name}/cmd/resume/R99", b"")
            while sum(e.kind is EventKind.COMMAND_IGNORED for e in sink.events) < 2 and time.monotonic() < deadline:
                time.sleep(0.005)
            sent["ticks_before"] = sink.ticks
            sent["t"] = time.monotonic()
            operator.put(f"fleetctl/{fleet.name}/cmd/stop", payload)

        putter = threading.Thread(target=put_stop_once_running, name="test-operator")
        putter.start()
        try:
            result = run_fleet(fleet, dry_run=True, realtime=True, duration_s=20.0,
                               sinks=[sink, Recorder(tmp_path / "run.mcap")], on_loop=when_running)
            ended = time.monotonic()
        finally:
            putter.join(timeout=25.0)
    finally:
        state_sub.undeclare()
        operator.close()
    assert "t" in sent, "the run ended before the stop was sent"
    assert result.ending.end is End.OPERATOR and result.ending.end.exit_status == EXIT_INTERRUPTED
    assert result.ending.detail.startswith("zenoh cmd/stop")
    assert sink.stopped_at - sent["t"] < 0.2, f"robots stopped {sink.stopped_at - sent['t']:.3f} s after the stop was put"
    assert ended - sent["t"] < 1.0  # and the recording closed
    assert sink.ticks > sent["ticks_before"] - 1  # junk did not stop it
    kinds = [e.kind for e in sink.events]
    assert kinds.count(EventKind.COMMAND_IGNORED) == 2
    assert any(e.kind is EventKind.STOP and "zenoh cmd/stop" in e.reason for e in sink.events)
    recorded = read_recording(tmp_path / "run.mcap").events
    assert any(e["kind"] == "stop" and "zenoh cmd/stop" in e["reason"] for e in recorded)
    assert sum(e["kind"] == "command_ignored" for e in recorded) == 2
