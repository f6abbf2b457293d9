"""Telemetry over a real Zenoh session on loopback: state and events out, the operator's
stop and resume commands in, through the session's command port."""

import json
import socket
import threading

import jsonschema
import yaml
import zenoh
from conftest import CEILING_S

from fleetctl.config import parse_fleet
from fleetctl.reasons import End, Ending
from fleetctl.session.run import run_fleet
from fleetctl.sinks.schemas import FLEET_STATE_SCHEMA
from fleetctl.sinks.telemetry import session_config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_state_and_events_are_published_and_a_zenoh_stop_ends_the_run(sim8_path):
    port = _free_port()
    data = yaml.safe_load(sim8_path.read_text())
    data["telemetry"] = {"enabled": True, "listen": [f"tcp/127.0.0.1:{port}"], "state_rate_hz": 20}
    data["limits"].update(v_max=0.5, w_max=2.0)  # a real-time run needs limits
    fleet = parse_fleet(yaml.safe_dump(data))[0]
    operator = zenoh.open(session_config(fleet.telemetry.model_copy(update={"listen": [], "connect": [f"tcp/127.0.0.1:{port}"]})))
    states, events, sent = [], [], {}
    enough, stop_heard = threading.Event(), threading.Event()

    def on_event(sample):
        events.append(json.loads(sample.payload.to_bytes()))
        if events[-1]["kind"] == "command_ignored" and "stop" not in sent:  # the resume was answered
            sent["stop"] = True
            operator.put("fleetctl/sim8/cmd/stop", "test operator")
            enough.set()
        if events[-1]["kind"] == "stop":
            stop_heard.set()

    def on_state(sample):
        states.append(json.loads(sample.payload.to_bytes()))
        if len(states) == 10 and not sent:
            sent["resume"] = True
            operator.put("fleetctl/sim8/cmd/resume/R3", "")

    subs = [operator.declare_subscriber("fleetctl/sim8/state", on_state),
            operator.declare_subscriber("fleetctl/sim8/events", on_event)]
    confirmed = {}
    try:
        result = run_fleet(fleet, dry_run=True, realtime=True, duration_s=30.0,
                           on_loop=lambda loop: confirmed.setdefault("gate", loop.safety))
        assert stop_heard.wait(CEILING_S), "the stop event was not published"
    finally:
        for sub in subs:
            sub.undeclare()
        operator.close()
    assert enough.is_set()
    assert result.ending == Ending(End.OPERATOR, "zenoh cmd/stop: test operator")
    assert result.verdict.duration_s < 5.0
    validator = jsonschema.Draft202012Validator(FLEET_STATE_SCHEMA)
    for state in states:
        validator.validate(state)
    ticks = [s["tick"] for s in states]
    assert ticks == sorted(ticks) and 4 <= ticks[1] - ticks[0] <= 6  # 20 Hz of a 100 Hz loop
    assert any(e["kind"] == "stop" and "zenoh" in e["reason"] for e in events)
    # R3 was not held: the session answered the resume, and the gate never heard of it
    assert any(e["kind"] == "command_ignored" and e["robots"] == ["R3"] and "not waiting" in e["reason"]
               for e in events), events
    assert confirmed["gate"].confirmed == ()
