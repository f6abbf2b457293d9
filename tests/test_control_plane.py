"""The operator's control plane on a real Zenoh session on loopback: a stop stops on any
payload, a resume only in its documented form, anything else is ignored and recorded."""

import threading

import pytest
import yaml
import zenoh
from conftest import CEILING_S

from fleetctl.agents.net import free_loopback_port
from fleetctl.sinks.reading import read_recording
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

class _Events(Sink):
    def __init__(self):
        self.events = []
        self.ticks = 0
        self.ignored = threading.Event()  # the junk commands were heard and set aside

    def on_tick(self, record):
        self.ticks += 1

    def on_event(self, event):
        self.events.append(event)
        if sum(e.kind is EventKind.COMMAND_IGNORED for e in self.events) == 2:
            self.ignored.set()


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
    assert parse_command("p", "p/cmd/stop", b"\xff").kind == "stop"


@pytest.mark.parametrize("key, payload, kind, detail", [
    ("p/cmd/resume/R2", b"", "resume", ""),
    ("p/cmd/resume/R2", b"checked by Ana", "resume", ""),
    ("p/cmd/resume/R9", b"", "resume", ""),  # which robots exist is the session's answer
    ("p/cmd/resume/R2", b"\xff\xfe", "ignored", "not UTF-8"),
    ("p/cmd/resume/R2", b"x" * (MAX_COMMAND_BYTES + 1), "ignored", "-byte payload"),
    ("p/cmd/resume", b"", "ignored", "unknown command"),
    ("p/cmd/stop/now", b"", "ignored", "unknown command"),
    ("p/cmd/reboot", b"\x00" * 10, "ignored", "10 bytes"),
])
def test_commands_other_than_stop_are_taken_only_in_their_documented_form(key, payload, kind, detail):
    cmd = parse_command("p", key, payload)
    assert cmd.kind == kind
    assert detail in cmd.detail


@pytest.mark.parametrize("payload", [b"\xff\xfe\xfd not utf-8", b"", b"\x00\xff" * (512 * 1024)],
                         ids=["binary", "empty", "1MB"])
def test_a_stop_with_any_payload_ends_a_realtime_run(sim8_path, payload, tmp_path):
    port = free_loopback_port()
    fleet = _fleet(sim8_path, port)
    sink = _Events()
    operator = _operator(fleet, port)
    sent = {}
    running = threading.Event()
    state_sub = operator.declare_subscriber(f"fleetctl/{fleet.name}/state", lambda sample: running.set())
    try:
        def put_stop_once_running():
            if not running.wait(CEILING_S):  # connected: the run's state reaches us
                return
            # junk first: it must neither stop the run nor break the subscriber
            operator.put(f"fleetctl/{fleet.name}/cmd/reboot", b"\xff" * 64)
            operator.put(f"fleetctl/{fleet.name}/cmd/resume/R99", b"")
            if sink.ignored.wait(CEILING_S):
                sent["ticks_before"] = sink.ticks
                operator.put(f"fleetctl/{fleet.name}/cmd/stop", payload)

        putter = threading.Thread(target=put_stop_once_running, name="test-operator")
        putter.start()
        try:
            result = run_fleet(fleet, dry_run=True, realtime=True, duration_s=600.0,
                               sinks=[sink, Recorder(tmp_path / "run.mcap")])
        finally:
            putter.join(timeout=CEILING_S)
    finally:
        state_sub.undeclare()
        operator.close()
    assert "ticks_before" in sent, "the run ended before the stop was sent"
    assert result.ending.end is End.OPERATOR and result.ending.end.exit_status == EXIT_INTERRUPTED
    assert result.ending.detail.startswith("zenoh cmd/stop")
    assert not any(e.kind is EventKind.STOP for e in sink.events[:-1])  # junk did not stop it
    kinds = [e.kind for e in sink.events]
    assert kinds.count(EventKind.COMMAND_IGNORED) == 2
    # answered by the session at the start of a tick: stamped with that tick's time
    ignored = [e for e in sink.events if e.kind is EventKind.COMMAND_IGNORED]
    assert any("unknown robot 'R99'" in e.reason for e in ignored)
    assert all(e.t * fleet.rate_hz == pytest.approx(round(e.t * fleet.rate_hz), abs=1e-6) for e in ignored)
    assert any(e.kind is EventKind.STOP and "zenoh cmd/stop" in e.reason for e in sink.events)
    recorded = read_recording(tmp_path / "run.mcap").events
    assert any(e["kind"] == "stop" and "zenoh cmd/stop" in e["reason"] for e in recorded)
    assert sum(e["kind"] == "command_ignored" for e in recorded) == 2


def test_a_stop_request_ends_the_run_before_its_next_tick(sim8_path, tmp_path):
    """On a simulated clock, where 'at once' is exact: a stop given to the session's command
    port during tick 100 is taken before tick 101, and the stop event (every link stopped
    and closed) is its last."""
    from fleetctl.config import load_fleet
    from fleetctl.operator import By, OperatorStop
    from fleetctl.reasons import Ending

    ports = []

    class StopAt(Sink):
        def on_tick(self, record):
            if record.tick == 100:
                ports[0].stop(OperatorStop(By.ZENOH, "cmd/stop: test"))

    record = tmp_path / "run.mcap"
    result = run_fleet(load_fleet(sim8_path), dry_run=True, duration_s=60.0, sinks=[StopAt(), Recorder(record)],
                       on_loop=lambda loop: ports.append(loop.commands), handle_signals=False)
    assert result.ending == Ending(End.OPERATOR, "zenoh cmd/stop: test") and result.ticks == 101
    rec = read_recording(record)
    assert rec.ticks == list(range(101))
    stop = rec.events[-1]
    assert stop["kind"] == "stop" and stop["tick"] == 101
    assert stop["t"] == pytest.approx(101 / 100.0)  # at tick 101's deadline, and no tick ran at it
