"""The session's operator-command port: the console and Zenoh telemetry hand their commands
to it and hold nothing of the loop or its gate; the loop applies them at its next tick,
stamped with that tick's time, and answers what it cannot take."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest
import zenoh
from conftest import CEILING_S

from fleetctl.agents.net import free_loopback_port
from fleetctl.cli.console import Console
from fleetctl.config import Telemetry, load_fleet
from fleetctl.operator import By, OperatorStop
from fleetctl.reasons import End, Ending, EventKind, Hold
from fleetctl.records import HoldState, RunInfo, TickRecord
from fleetctl.session.adapters import open_adapters
from fleetctl.clock import SimClock
from fleetctl.session.gate import SafetyGate
from fleetctl.session.loop import ControlLoop
from fleetctl.sinks.base import Sink
from fleetctl.sinks.telemetry import ZenohTelemetry, session_config
from fleetctl.types import RobotStatus


class FakePort:
    """An operator port that only records what it is given."""

    def __init__(self, expected: int):
        self.calls: list[tuple] = []
        self.expected = expected
        self.all_in = threading.Event()

    def _record(self, *call) -> None:
        self.calls.append(call)
        if len(self.calls) >= self.expected:
            self.all_in.set()

    def stop(self, request: OperatorStop) -> None:
        self._record("stop", request)

    def resume(self, robot_id: str, by: By) -> None:
        self._record("resume", robot_id, by)

    def ignore(self, by: By, detail: str, robot: str | None = None) -> None:
        self._record("ignore", by, detail, robot)


def _holds_nothing_of_the_session(*objects) -> None:
    for obj in objects:
        held = [type(v).__name__ for v in vars(obj).values() if isinstance(v, (ControlLoop, SafetyGate))]
        assert not held, f"{type(obj).__name__} holds {held}"


def _record(holds: HoldState, link_status: dict) -> TickRecord:
    n, z = 2, np.zeros((2, 2))
    return TickRecord(tick=0, t=0.0, t_ns=0, ref_p=np.zeros(2), ref_v=np.zeros(2), pose=np.zeros((n, 3)),
                      pose_valid=np.ones(n, bool), pose_age_s=np.zeros(n), front=z, distances=np.zeros(1), target=z,
                      nominal=z, repulsive=z, u=z, v=np.zeros(n), w=np.zeros(n), saturated=np.zeros(n, bool),
                      stopped=np.ones(n, bool), lateness_s=0.0, compute_s=0.0, link_status=link_status, holds=holds)


def test_the_console_gives_its_keys_to_the_port_alone():
    port = FakePort(expected=2)
    read_fd, write_fd = os.pipe()
    try:
        with Console(fd=read_fd) as console:
            console.attach(port)
            # R2 and R3 wait for the operator; only R3's link answers again
            holds = HoldState({"R2": frozenset({Hold.LINK_LOST}), "R3": frozenset({Hold.LINK_LOST})})
            console.on_tick(_record(holds, {"R2": RobotStatus(connected=False, lost=True),
                                            "R3": RobotStatus(connected=True, motors_enabled=True)}))
            assert console.keys() == "r: resume R3 · q: stop"
            os.write(write_fd, b"rq")
            assert port.all_in.wait(CEILING_S), port.calls
            _holds_nothing_of_the_session(console)
    finally:
        os.close(read_fd)
        os.close(write_fd)
    assert port.calls == [("resume", "R3", By.CONSOLE), ("stop", OperatorStop(By.CONSOLE, "key 'q'"))]
    assert port.calls[1][1].ending == Ending(End.OPERATOR, "console key 'q'")


def _heard(operator, key: str) -> tuple:
    """A publisher on ``key`` and an event set once a subscriber of it is known."""
    matched = threading.Event()
    pub = operator.declare_publisher(key)
    listener = pub.declare_matching_listener(lambda status: status.matching and matched.set())
    if pub.matching_status.matching:
        matched.set()
    return pub, listener, matched


def test_zenoh_telemetry_gives_the_commands_it_hears_to_the_port_alone(sim8_path):
    fleet = load_fleet(sim8_path)
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    port = FakePort(expected=3)
    telemetry = ZenohTelemetry(Telemetry(listen=[endpoint]), "t", port)
    telemetry.on_start(RunInfo.of(fleet, "", ("sim", "sim"), True, 0))
    operator = zenoh.open(session_config(Telemetry(connect=[endpoint])))
    pub, listener, matched = _heard(operator, "fleetctl/t/cmd/reboot")  # cmd/** is declared after cmd/stop
    try:
        assert matched.wait(CEILING_S), "the command plane never subscribed"
        operator.put("fleetctl/t/cmd/resume/R3", b"checked")
        pub.put(b"\x00" * 3)
        operator.put("fleetctl/t/cmd/stop", b"bumper")
        assert port.all_in.wait(CEILING_S), port.calls
        _holds_nothing_of_the_session(telemetry, telemetry._plane)
    finally:
        listener.undeclare()
        pub.undeclare()
        operator.close()
        telemetry.on_stop(Ending(End.OPERATOR))
    assert sorted(port.calls, key=lambda c: c[0]) == [
        ("ignore", By.ZENOH, "unknown command 'fleetctl/t/cmd/reboot' (3 bytes)", None),
        ("resume", "R3", By.ZENOH),
        ("stop", OperatorStop(By.ZENOH, "cmd/stop: bumper")),
    ]


class _FlakyLink:
    """A robot link whose status says lost while ``lost`` is set."""

    capabilities = frozenset()

    def __init__(self, inner):
        self.inner, self.lost = inner, False

    def connect(self) -> None:
        self.inner.connect()

    def send(self, v: float, w: float) -> None:
        self.inner.send(v, w)

    def stop(self) -> None:
        self.inner.stop()

    def close(self) -> None:
        self.inner.close()

    def status(self) -> RobotStatus:
        return RobotStatus(connected=False, lost=True) if self.lost else self.inner.status()


class _Script(Sink):
    """Runs ``steps[k](record)`` after tick k; keeps every event and each tick's holds."""

    def __init__(self, steps):
        self.steps, self.events, self.holds = steps, [], {}

    def on_tick(self, record) -> None:
        self.holds[record.tick] = record.holds
        if step := self.steps.get(record.tick):
            step(record)

    def on_event(self, event) -> None:
        self.events.append(event)


def test_the_loop_applies_a_resume_and_a_stop_at_its_next_tick_with_its_own_time(sim8_path):
    fleet = load_fleet(sim8_path)
    clock = SimClock()
    source, links, _, _ = open_adapters(fleet, clock, dry_run=True)
    flaky = links["R3"] = _FlakyLink(links["R3"])
    loop = None

    def lose(_rec):
        flaky.lost = True

    def reconnect(_rec):
        flaky.lost = False

    def resume(_rec):  # R3 waits for the operator; R1 does not; R9 does not exist
        for rid in ("R3", "R1", "R9"):
            loop.commands.resume(rid, By.ZENOH)

    def stop(_rec):
        loop.commands.stop(OperatorStop(By.CONSOLE, "key 'q'"))

    script = _Script({20: lose, 30: reconnect, 40: resume, 60: stop})
    loop = ControlLoop(fleet, source, links, clock, [script], log_events=False)
    source.start()
    try:
        for link in links.values():
            link.connect()
        ending = loop.run(10.0)
    finally:
        source.close()
    period = 1.0 / fleet.rate_hz
    assert Hold.LINK_LOST in script.holds[39].robot["R3"]  # back, but waiting for the operator
    answered = [e for e in script.events if e.t == pytest.approx(41 * period, abs=1e-12)]
    kinds = [(e.kind, e.robots) for e in answered]
    assert (EventKind.OPERATOR_RESUME, ("R3",)) in kinds and (EventKind.RESUME, ("R3",)) in kinds
    ignored = [e for e in answered if e.kind is EventKind.COMMAND_IGNORED]
    assert [(e.robots, e.data["by"]) for e in ignored] == [(("R1",), "zenoh"), ((), "zenoh")]
    assert "not waiting for the operator" in ignored[0].reason and "unknown robot 'R9'" in ignored[1].reason
    assert not any(e.kind is EventKind.COMMAND_IGNORED for e in script.events if e not in answered)
    assert "R3" not in script.holds[41].robot and "R3" in script.holds[40].robot
    # the stop, asked for during tick 60: no tick 61 ran, the stop event has its time
    assert ending == Ending(End.OPERATOR, "console key 'q'") and loop.ticks == 61
    last = script.events[-1]
    assert last.kind is EventKind.STOP and last.t == pytest.approx(61 * period, abs=1e-12)


class _Gate:
    """A gate that holds ``lost`` for their lost link and records confirmations."""

    def __init__(self, lost):
        self.lost, self.confirmed = set(lost), []

    def reasons(self, robot_id):
        return {Hold.LINK_LOST} if robot_id in self.lost else set()

    def confirm_resume(self, robot_id):
        self.confirmed.append(robot_id)


def test_an_agents_port_answers_for_its_own_robot_and_leaves_the_others_to_theirs():
    from fleetctl.session.commands import MAX_PENDING, CommandPort

    stops, gate = [], _Gate(lost={"R1", "R2"})
    port = CommandPort(("R1", "R2"), stops.append, drives=("R1",))
    port.resume("R2", By.ZENOH)  # R2's agent answers this one
    port.ignore(By.ZENOH, "resume of 'R2' with a payload that is not UTF-8", "R2")
    port.resume("R1", By.ZENOH)
    port.resume("R1", By.CONSOLE)  # twice: confirmed once
    port.ignore(By.ZENOH, "resume of 'R7' with a payload that is not UTF-8", "R7")
    port.stop(OperatorStop(By.SIGNAL, "SIGTERM"))
    events = port.apply(2.5, gate)
    assert gate.confirmed == ["R1"] and stops == [Ending(End.OPERATOR, "SIGTERM")]
    assert [(e.kind, e.t, e.robots) for e in events] == [(EventKind.COMMAND_IGNORED, 2.5, ())]
    assert "'R7'" in events[0].reason and not port.pending
    # a flood is bounded: the excess is counted, not queued
    for k in range(MAX_PENDING + 50):
        port.ignore(By.ZENOH, f"junk {k}")
    assert len(port.apply(3.0, gate)) == MAX_PENDING and port.dropped == 50
