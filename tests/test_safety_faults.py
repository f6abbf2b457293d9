"""Fault injection over the real protocols: fleetctl drives emulated AmigoBots (ARIA over
TCP) from a Motive-like NatNet streamer on loopback; each test asserts what the robots
were commanded (as the emulators received it) and what the run recorded."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from fleetctl.config import parse_fleet
from fleetctl.reasons import End
from fleetctl.session.run import run_fleet
from fleetctl.sinks.base import Sink
from fleetctl.sinks.recorder import Recorder
from tools.fakelab import FakeLab

ROOT = Path(__file__).resolve().parents[1]
LAB4 = yaml.safe_load((ROOT / "config" / "lab4.yaml").read_text())


class Watch(Sink):
    """Loop sink: every tick's stops and the emulators' commanded setpoints; faults on cue."""

    def __init__(self, lab: FakeLab, cues=()):
        self.lab, self.cues = lab, sorted(cues, key=lambda c: c[0])
        self.t, self.stopped, self.commanded, self.events = [], [], [], []

    def on_tick(self, rec) -> None:
        while self.cues and rec.t >= self.cues[0][0]:
            self.cues.pop(0)[1]()
        self.t.append(rec.t)
        self.stopped.append(rec.stopped.copy())
        self.commanded.append([r.commanded() for r in self.lab.robots.values()])

    def on_event(self, event) -> None:
        self.events.append(event)

    def arrays(self):
        return np.array(self.t), np.array(self.stopped), np.array(self.commanded)


#: A loaded test machine may stall a tick now and then; overruns have their own tests.
TOLERANT = {"overrun_s": 0.5}


def _run(lab: FakeLab, duration: float, watch: Watch, record: Path | None = None, **safety):
    fleet = parse_fleet(yaml.safe_dump(lab.fleet_data(**TOLERANT, **safety)), "<fake lab>")[0]
    sinks = [watch] + ([Recorder(record)] if record else [])
    return run_fleet(fleet, dry_run=False, duration_s=duration, sinks=sinks)


def recorded_events(path: Path) -> list[tuple[str, tuple[str, ...]]]:
    """(kind, robots) of every event in a recording, in order."""
    with path.open("rb") as f:
        return [(e["kind"], tuple(e["robots"])) for e in
                (json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/fleet/events")]


def _moving(fleet_data, **limits):
    data = yaml.safe_load(yaml.safe_dump(fleet_data))
    data["limits"] = {"l": 0.15, "v_max": 0.4, "w_max": 0.8, **limits}  # within the AmigoBot's reach
    return data


def test_untracked_body_stops_only_its_robot_then_it_resumes(tmp_path):
    with FakeLab(_moving(LAB4)) as lab:
        cues = [(1.0, lambda: lab.streamer.set_tracked("amigo2", False)),
                (1.5, lambda: lab.streamer.set_tracked("amigo2", True))]
        watch = Watch(lab, cues)
        result = _run(lab, 3.0, watch, tmp_path / "untracked.mcap", pose_resume_s=0.3)
    t, stopped, cmd = watch.arrays()
    r2 = 1
    blackout = (t > 1.1) & (t < 1.5)
    assert stopped[blackout, r2].all(), f"R2 must be stopped while untracked: {watch.events}"
    first = t[np.argmax(stopped[:, r2] & (t >= 1.0))]
    assert first <= 1.0 + 0.1, watch.events  # next frame (8 ms), its latency (5 ms), next tick; slack for load
    resumed = t[(t > 1.5) & ~stopped[:, r2]]
    assert len(resumed), f"R2 never resumed: {watch.events}"
    # while R2 is out (and until it is back), the others keep going
    assert not stopped[(t > 0.3) & (t < resumed[0])][:, [0, 2, 3]].any(), f"the others keep going: {watch.events}"
    # the emulated R2 was commanded to stand still (the last setpoint it received is zero)
    settle = (t > 1.3) & (t < 1.5)
    assert np.allclose(cmd[settle, r2], 0.0), cmd[settle, r2]
    assert not np.allclose(cmd[settle][:, 3], 0.0)  # the main leader is still driving
    assert 1.75 <= resumed[0] <= 2.1, (resumed[:1], watch.events)  # after 0.3 s of fresh poses
    kinds = recorded_events(tmp_path / "untracked.mcap")
    assert ("stale_pose", ("R2",)) in kinds and ("resume", ("R2",)) in kinds
    assert kinds.index(("stale_pose", ("R2",))) < kinds.index(("resume", ("R2",)))
    assert result.ending.end is End.DURATION


def test_stream_stops_and_every_robot_stops(tmp_path):
    with FakeLab(_moving(LAB4)) as lab:
        watch = Watch(lab, [(1.0, lab.streamer.stop_stream)])
        _run(lab, 2.0, watch, tmp_path / "silent.mcap")
    t, stopped, cmd = watch.arrays()
    after = t > 1.0 + 0.2 + 0.03  # pose_timeout_s plus a tick and the last frame's latency
    assert stopped[after].all()
    assert np.allclose(cmd[t > 1.4], 0.0)
    assert not stopped[(t > 0.2) & (t < 1.0)].any()
    assert any(e.kind == "hold_all" and "no_poses" in e.reason for e in watch.events)
    kinds = recorded_events(tmp_path / "silent.mcap")
    assert {("stale_pose", (rid,)) for rid in ("R1", "R2", "R3", "R4")} <= set(kinds)


def test_dropped_link_marks_robot_lost_others_follow_policy(tmp_path):
    with FakeLab(_moving(LAB4)) as lab:
        r3 = lab.robots["R3"]
        watch = Watch(lab, [(1.0, r3.drop_link)])
        _run(lab, 3.0, watch, tmp_path / "lost.mcap")  # default policy: hold_all
        lost = [e for e in watch.events if e.kind == "link_lost"]
        assert lost and lost[0].robots == ("R3",)
        t_lost = lost[0].t
        assert t_lost < 1.0 + 1.5  # within the link's SIP timeout
        t, stopped, cmd = watch.arrays()
        assert stopped[t > t_lost + 0.02].all(), "hold_all: every robot held"
        # the others were commanded to zero; the dropped one stopped by its own watchdog
        assert np.allclose(cmd[t > t_lost + 0.3][:, [0, 1, 3]], 0.0)
        assert r3.wait_for(lambda r: np.allclose(r.velocity(), 0.0, atol=1e-3), timeout=3.0)
    kinds = recorded_events(tmp_path / "lost.mcap")
    assert ("link_lost", ("R3",)) in kinds and ("hold_all", ("R1", "R2", "R3", "R4")) in kinds


def test_distance_estop_fires_before_the_hard_limit(tmp_path):
    data = {
        "name": "headon", "rate_hz": 50, "duration_s": 6,
        "limits": {"v_max": 0.3, "w_max": 2.0},
        "robots": [{"id": "R1", "role": "follower", "body": "a1"}, {"id": "R2", "role": "main_leader", "body": "a2"}],
        "graph": {"R1": ["R2"]},  # R1 drives onto R2, while R2 drives its line towards R1
        "trajectory": {"kind": "line", "start": [0.0, 0.0], "direction": [1.0, 0.0], "speed": 0.1},
        "gains": {"k_m": 1.0, "k_f": 2.0, "k_c": 3.0},
        "avoidance": {"enabled": False},
        "safety": {"preflight": {"enabled": False}},
        "sim": {"initial": {"R1": {"front": [1.0, 0.0], "theta": 3.14159}, "R2": {"front": [0.0, 0.0], "theta": 0.0}}},
    }
    with FakeLab(data) as lab:
        distances = []
        watch = Watch(lab)
        watch.on_tick = (lambda orig: lambda rec: (orig(rec), distances.append(float(np.hypot(*(rec.front[0] - rec.front[1]))))))(watch.on_tick)
        _run(lab, 6.0, watch, tmp_path / "headon.mcap", preflight={"enabled": False})
        hard = 0.75 * 0.2
        estops = [e for e in watch.events if e.kind == "estop"]
        assert estops, "the pair must be e-stopped"
        assert min(distances) >= hard, f"closest {min(distances):.3f} m crossed the hard limit {hard} m"
        assert min(distances) < 0.2  # the law's d was crossed: avoidance really was off
        for robot in lab.robots.values():
            assert "E_STOP" in [c.name for c in robot.commands()]
    assert ("estop", ("R1",)) in recorded_events(tmp_path / "headon.mcap")


def _fleetctl(args, **kw):
    return subprocess.Popen([sys.executable, "-m", "fleetctl", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def _wait_driving(lab: FakeLab, timeout: float = 20.0) -> None:
    main = lab.robots["R4"]
    assert main.wait_for(lambda r: abs(r.commanded()[0]) > 0.01, timeout), "fleetctl never drove the robots"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM", "SIGINT twice", "zenoh"])
def test_operator_stop_stops_and_closes_every_robot_within_100_ms(tmp_path, how):
    import zenoh

    from fleetctl.config import Telemetry
    from fleetctl.sinks.telemetry import session_config

    port = _free_port()
    with FakeLab(_moving(LAB4)) as lab:
        data = lab.fleet_data(**TOLERANT)
        data["telemetry"] = {"enabled": True, "listen": [f"tcp/127.0.0.1:{port}"]}
        fleet = tmp_path / "fake.yaml"
        fleet.write_text(yaml.safe_dump(data))
        record = tmp_path / "run.mcap"
        proc = _fleetctl(["run", "--fleet", str(fleet), "--duration", "60", "--record", str(record)])
        operator, heard = None, threading.Event()
        try:
            _wait_driving(lab)
            operator = zenoh.open(session_config(Telemetry(connect=[f"tcp/127.0.0.1:{port}"])))
            sub = operator.declare_subscriber("fleetctl/lab4/state", lambda _s: heard.set())
            assert heard.wait(10.0), "no telemetry heard from the run"
            sent = time.monotonic()
            if how == "zenoh":
                operator.put("fleetctl/lab4/cmd/stop", "test operator")
            else:
                proc.send_signal(signal.SIGTERM if how == "SIGTERM" else signal.SIGINT)
                if how == "SIGINT twice":
                    time.sleep(0.02)
                    proc.send_signal(signal.SIGINT)  # must not skip the stops
            out, _ = proc.communicate(timeout=20)
        finally:
            proc.kill()
            if operator is not None:
                sub.undeclare()
                operator.close()
        assert proc.returncode == 130, out
        for rid, robot in lab.robots.items():
            after = robot.commands(since=sent)
            names = [c.name for c in after]
            assert any(c.number == 2 for c in after), f"{rid} got no CLOSE (command 2): {names}"
            stop = next(c for c in after if c.name in ("VEL", "E_STOP") and (c.arg in (0, None)))
            close = next(c for c in after if c.number == 2)  # CLOSE shares its number with SYNC2
            assert stop.t - sent < 0.1, f"{rid} stop after {stop.t - sent:.3f} s"
            assert close.t - sent < 0.1, f"{rid} CLOSE after {close.t - sent:.3f} s"
            assert not robot.is_open
    with record.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 0
    stop_events = [e for e in recorded_events(record) if e[0] == "stop"]
    assert len(stop_events) == 1


def test_sigkill_leaves_robots_to_their_watchdogs(tmp_path):
    # like a serial link or a wireless bridge: the robot does not see the client die
    with FakeLab(_moving(LAB4), close_on_disconnect=False) as lab:
        fleet = lab.write_fleet(tmp_path / "fake.yaml")
        proc = _fleetctl(["run", "--fleet", str(fleet), "--duration", "60", "--no-record"])
        try:
            _wait_driving(lab)
            time.sleep(0.5)
            killed = time.monotonic()
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            proc.kill()
        for rid, robot in lab.robots.items():
            assert robot.wait_for(lambda r: r.watchdog_tripped, timeout=killed + 2.2 - time.monotonic()), \
                f"{rid}: watchdog did not trip within 2 s of the kill"
        for rid, robot in lab.robots.items():
            # then it brakes at its deceleration (0.75 m/s² from at most 0.4 m/s)
            stopped = robot.wait_for(lambda r: np.allclose(r.velocity(), 0.0, atol=1e-3),
                                     timeout=killed + 2.9 - time.monotonic())
            assert stopped, f"{rid} still moving"


def test_colliding_fleet_is_refused_then_forced(tmp_path):
    data = yaml.safe_load(yaml.safe_dump(LAB4))
    data["avoidance"] = {"enabled": False}
    data["graph"]["R1"] = ["R2"]  # the follower drives onto a leader
    with FakeLab(data) as lab:
        fleet = lab.write_fleet(tmp_path / "collide.yaml")
        refused = _fleetctl(["run", "--fleet", str(fleet), "--duration", "5", "--no-record"])
        out, _ = refused.communicate(timeout=60)
        assert refused.returncode == 4, out
        assert "REFUSED" in out and "collision predicted" in out
        assert all(not r.motors_enabled for r in lab.robots.values())  # nothing moved
        record = tmp_path / "forced.mcap"
        # as long as the refused run, so the preflight predicts the same collision
        forced = _fleetctl(["run", "--fleet", str(fleet), "--duration", "5", "--force", "--record", str(record)])
        out, _ = forced.communicate(timeout=60)
        assert forced.returncode in (0, 3, 5), out  # the gate may e-stop the pair it drives together
    with record.open("rb") as f:
        events = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/fleet/events"]
    assert any(e["kind"] == "preflight_forced" for e in events)
