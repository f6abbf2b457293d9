"""``fleetctl watch``: its view rendered from a recorded state, and live from a short run."""

import re
import threading
import time
from pathlib import Path

import yaml
from conftest import wait_until
import zenoh
from rich.console import Console

from fleetctl.agents.net import free_loopback_port
from fleetctl.agents.watch import (
    RobotView,
    View,
    Watcher,
    render,
    update_from_event,
    update_from_row,
    update_from_state,
)
from fleetctl.sinks.reading import read_recording
from fleetctl.config import parse_fleet
from fleetctl.reasons import End, Ending
from fleetctl.session.run import run_fleet
from fleetctl.sinks.telemetry import session_config

RECORDING = Path(__file__).parent / "data" / "legacy-sim8-1.5s.mcap"


def _text(view, now_s) -> str:
    console = Console(record=True, width=200, color_system=None)
    console.print(render(view, now_s))
    return console.export_text()


def _view(ids):
    return View("sim8", {rid: RobotView(rid) for rid in ids})


def test_a_recorded_state_renders_every_robot_with_its_pose_command_and_state():
    rec = read_recording(RECORDING)
    state = rec.states[rec.ticks[-1]]
    view = _view([r["id"] for r in state["robots"]])
    update_from_state(view, state, now_s=100.0)
    update_from_event(view, {"t": 1.2, "kind": "stale_pose", "reason": "pose stale or not tracked", "robots": ["R3"]})
    view.robots["R3"].stopped = True
    text = _text(view, now_s=100.1)
    r1 = state["robots"][0]
    assert f"{r1['pose']['x']:+.2f}, {r1['pose']['y']:+.2f}" in text
    assert f"{r1['v']:+.2f}, {r1['w']:+.2f}" in text
    assert "held: stale_pose" in text and "stale_pose: pose stale or not tracked" in text
    assert text.count("moving") == len(state["robots"]) - 1
    update_from_event(view, {"t": 1.5, "kind": "resume", "reason": "stale_pose cleared", "robots": ["R3"], "cause": "stale_pose"})
    assert view.robots["R3"].holds == ()
    assert "LOST (silent 1.0 s)" in _text(view, now_s=101.0)  # nothing heard for a second


def test_an_agent_row_shows_its_pose_age_lateness_and_holds():
    view = _view(["R1", "R2"])
    update_from_row(view, {"id": "R2", "tick": 7, "pose": [0.5, -0.25, 1.0], "front": [0.6, -0.1], "v": 0.2, "w": -0.4,
                           "pose_age_s": 0.0123, "stopped": True, "holds": ["stale_neighbour"], "lateness_s": 0.0021},
                    now_s=5.0)
    text = _text(view, now_s=5.1)
    assert "+0.50, -0.25, +1.00" in text and "0.012 s" in text and "2.10 ms" in text
    assert "held: stale_neighbour" in text and "no data" in text  # R1 never heard from


def test_watch_follows_a_central_run_live(sim8_path):
    port = free_loopback_port()
    data = yaml.safe_load(sim8_path.read_text())
    data["telemetry"] = {"enabled": True, "listen": [f"tcp/127.0.0.1:{port}"], "state_rate_hz": 20}
    data["limits"].update(v_max=0.5, w_max=2.0)  # a real-time run needs limits
    fleet = parse_fleet(yaml.safe_dump(data))[0]
    session = zenoh.open(session_config(fleet.telemetry.model_copy(update={"listen": [], "connect": [f"tcp/127.0.0.1:{port}"]})))
    w = Watcher(fleet, session)
    w.open()
    seen = {}

    def stop_once_watched(loop):
        def watched() -> bool:
            with w.lock:
                if all(rv.tick >= 20 for rv in w.view.robots.values()):
                    seen["text"] = _text(w.view, time.monotonic())
            return "text" in seen

        def watch_then_stop():
            wait_until(watched)
            loop.request_stop(Ending(End.OPERATOR, "watched"))

        t = threading.Thread(target=watch_then_stop, name="test-watch")
        t.start()
        seen["thread"] = t

    try:
        run_fleet(fleet, dry_run=True, realtime=True, duration_s=600.0, on_loop=stop_once_watched)
        seen["thread"].join()
    finally:
        w.close()
        session.close()
    assert "text" in seen, "the watch saw every robot"
    assert "sim8 — central" in seen["text"]
    assert all(r.id in seen["text"] for r in fleet.robots)
    assert seen["text"].count("moving") == 8
    # the central run's telemetry carries each pose's age and the tick's lateness
    assert len(re.findall(r"\b0\.0\d\d s\b", seen["text"])) == 8
    assert len(re.findall(r"\d+\.\d\d ms", seen["text"])) == 8
