"""Fault injection over the real protocols: fleetctl drives emulated AmigoBots (ARIA over
TCP) from a Motive-like NatNet streamer on loopback; each test asserts what the robots
were commanded (as the emulators received it) and what the run recorded.

The runs are real-time: a loaded host may stall the loop, and an overrun or stale-pose hold
is then the loop's correct answer. The tests judge on the run's own timeline (tick times,
events, each tick's pose validity) and excuse exactly the holds the run recorded for it."""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import CEILING_S
from mcap.reader import make_reader

from fleetctl.sinks.reading import read_recording
from fleetctl.config import parse_fleet
from fleetctl.reasons import End, EventKind, Hold
from fleetctl.session.run import run_fleet
from fleetctl.sinks.base import Sink
from fleetctl.sinks.recorder import Recorder
from tools.fakelab import FakeLab

ROOT = Path(__file__).resolve().parents[1]
LAB4 = yaml.safe_load((ROOT / "config" / "lab4.yaml").read_text())
#: For the runs that test what ends them: their preflight is tested elsewhere.
NO_PREFLIGHT = {"preflight": {"enabled": False}}


class Watch(Sink):
    """Loop sink: every tick's stops, pose validity and the emulators' commanded setpoints;
    faults on cue."""

    def __init__(self, lab: FakeLab, cues=()):
        self.lab, self.cues = lab, sorted(cues, key=lambda c: c[0])
        self.t, self.stopped, self.valid, self.commanded, self.events = [], [], [], [], []

    def on_tick(self, rec) -> None:
        while self.cues and rec.t >= self.cues[0][0]:
            self.cues.pop(0)[1]()
        self.t.append(rec.t)
        self.stopped.append(rec.stopped.copy())
        self.valid.append(rec.pose_valid.copy())
        self.commanded.append([r.commanded() for r in self.lab.robots.values()])

    def on_event(self, event) -> None:
        self.events.append(event)

    def arrays(self):
        return np.array(self.t), np.array(self.stopped), np.array(self.commanded)

    def held(self, hold: Hold, robot: str | None = None) -> np.ndarray:
        """Per tick: was ``robot`` (None: the fleet) held for ``hold``, as the run's events say?"""
        start, end = (EventKind.HOLD_ALL, EventKind.RELEASE) if robot is None else (hold, EventKind.RESUME)
        t, mask, since = np.array(self.t), np.zeros(len(self.t), dtype=bool), None
        for e in self.events:
            if robot is not None and robot not in e.robots:
                continue
            if e.kind is start and (robot is not None or e.cause is hold):
                since = e.t if since is None else since
            elif e.kind is end and e.cause is hold and since is not None:
                mask |= (t >= since) & (t < e.t)
                since = None
        return mask | (t >= since) if since is not None else mask

    def stalled(self) -> np.ndarray:
        """Per tick and robot: held for what a stalled host causes (the loop overran, the
        poses came late), as the run recorded it: the only stops a test may excuse."""
        fleet = self.held(Hold.OVERRUN) | self.held(Hold.NO_POSES)
        return np.stack([fleet | self.held(Hold.STALE_POSE, rid) for rid in self.lab.robots], axis=1)


def _run(lab: FakeLab, duration: float, watch: Watch, record: Path | None = None, **safety):
    fleet = parse_fleet(yaml.safe_dump(lab.fleet_data(**safety)), "<fake lab>")[0]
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
    valid, stalled = np.array(watch.valid), watch.stalled()
    r2, others = 1, [0, 2, 3]
    untracked = ~valid[:, r2] & (t >= 1.0)
    assert untracked.any(), "R2's untracked frames never reached the loop"
    assert stopped[~valid[:, r2], r2].all(), f"R2 must be stopped at every tick without its pose: {watch.events}"
    # while R2 is out (and until it is back), the others keep going, unless the host stalled
    resume = next(e for e in watch.events if e.kind is EventKind.RESUME and e.cause is Hold.STALE_POSE
                  and e.robots == ("R2",))
    window = (t > 0.3) & (t < resume.t)
    assert not (stopped & ~stalled)[window][:, others].any(), f"the others keep going: {watch.events}"
    # the emulated R2 was commanded to stand still while it was held
    assert np.any(np.all(cmd[stopped[:, r2], r2] == 0.0, axis=1)), cmd[stopped[:, r2], r2]
    # it resumes after 0.3 s of fresh poses, counted on the run's own tick times
    back = t[(t > t[untracked & (t < resume.t)][-1]) & valid[:, r2]][0]
    assert 0.3 - 1e-9 <= resume.t - back < 0.3 + 1.0 / LAB4["rate_hz"], (back, resume.t)
    kinds = recorded_events(tmp_path / "untracked.mcap")
    assert ("stale_pose", ("R2",)) in kinds and ("resume", ("R2",)) in kinds
    assert kinds.index(("stale_pose", ("R2",))) < kinds.index(("resume", ("R2",)))
    assert result.ending.end is End.DURATION


def test_stream_stops_and_every_robot_stops(tmp_path):
    with FakeLab(_moving(LAB4)) as lab:
        watch = Watch(lab, [(1.0, lab.streamer.stop_stream)])
        _run(lab, 2.0, watch, tmp_path / "silent.mcap")
    t, stopped, cmd = watch.arrays()
    valid = np.array(watch.valid)
    silent = ~valid.any(axis=1)
    assert silent[-1], "every pose must be stale once the stream stopped"
    first = np.argmax(silent & (t >= 1.0))
    assert stopped[first:].all(), "from the first tick without a fresh pose, every robot stopped"
    assert np.allclose(cmd[-1], 0.0), cmd[-1]  # and each emulator's setpoint is zero
    before = (t > 0.2) & (t < 1.0)
    assert not (stopped & ~watch.stalled())[before].any(), watch.events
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
        held = next(e.t for e in watch.events if e.kind == "hold_all" and e.cause is Hold.LINK_LOST)
        assert held == t_lost, watch.events  # the policy acts in the tick that found the link lost
        t, stopped, cmd = watch.arrays()
        assert stopped[t >= t_lost].all(), "hold_all: every robot held"
        # the others were commanded to zero; the dropped one stopped by its own watchdog
        assert np.allclose(cmd[-1][[0, 1, 3]], 0.0), cmd[-1]
        assert r3.wait_for(lambda r: np.allclose(r.velocity(), 0.0, atol=1e-3), timeout=CEILING_S)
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


def _wait_driving(lab: FakeLab, run) -> None:
    """Until the loop runs (its first progress line) and the main leader is driven."""
    run.wait_line(r"^t = .* moving \d/4")
    main = lab.robots["R4"]
    assert main.wait_for(lambda r: abs(r.commanded()[0]) > 0.01, CEILING_S), f"never drove the robots:\n{run.output}"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop_index(commands) -> int | None:
    """Where the first stop (VEL 0 or E_STOP) is among received commands."""
    return next((k for k, c in enumerate(commands) if c.name in ("VEL", "E_STOP") and c.arg in (0, None)), None)


@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM", "SIGINT twice", "zenoh"])
def test_operator_stop_stops_and_closes_every_robot(tmp_path, fleetctl, how):
    import zenoh

    from fleetctl.config import Telemetry
    from fleetctl.sinks.telemetry import session_config

    port = _free_port()
    with FakeLab(_moving(LAB4)) as lab:
        data = lab.fleet_data(**NO_PREFLIGHT)
        data["telemetry"] = {"enabled": True, "listen": [f"tcp/127.0.0.1:{port}"]}
        fleet = tmp_path / "fake.yaml"
        fleet.write_text(yaml.safe_dump(data))
        record = tmp_path / "run.mcap"
        run = fleetctl("run", "--fleet", fleet, "--duration", 600, "--record", record)
        _wait_driving(lab, run)
        operator, heard = zenoh.open(session_config(Telemetry(connect=[f"tcp/127.0.0.1:{port}"]))), threading.Event()
        sub = operator.declare_subscriber("fleetctl/lab4/state", lambda _s: heard.set())
        try:
            assert heard.wait(CEILING_S), "no telemetry heard from the run"
            sent = time.monotonic()
            if how == "zenoh":
                operator.put("fleetctl/lab4/cmd/stop", "test operator")
            else:
                run.proc.send_signal(signal.SIGTERM if how == "SIGTERM" else signal.SIGINT)
                if how == "SIGINT twice":  # the second while the first is handled: robots being stopped
                    assert lab.robots["R4"].wait_for(lambda r: _stop_index(r.commands(since=sent)) is not None,
                                                     CEILING_S), run.output
                    run.proc.send_signal(signal.SIGINT)  # must not skip the stops
            code, out = run.finish()
        finally:
            sub.undeclare()
            operator.close()
        assert code == 130, out
        for rid, robot in lab.robots.items():
            after = robot.commands(since=sent)
            names = [(c.name, c.arg) for c in after]
            stop = _stop_index(after)
            close = next((k for k, c in enumerate(after) if c.number == 2), None)  # CLOSE shares 2 with SYNC2
            assert stop is not None and close is not None and stop < close, f"{rid}: no stop, then CLOSE: {names}"
            moving = [c for c in after[stop:] if c.name in ("VEL", "RVEL", "VEL2") and c.arg]
            assert not moving, f"{rid} was driven after its stop: {names}"
            assert not robot.is_open
    rec = read_recording(record)
    assert rec.complete
    stops = [e for e in rec.events if e["kind"] == "stop"]
    assert len(stops) == 1 and stops[0]["cause"] == "operator", stops
    assert stops[0] is rec.events[-1] and stops[0]["tick"] == len(rec.ticks)  # no tick ran after it


def test_sigkill_leaves_robots_to_their_watchdogs(tmp_path, fleetctl):
    # like a serial link or a wireless bridge: the robot does not see the client die
    with FakeLab(_moving(LAB4), close_on_disconnect=False) as lab:
        fleet = lab.write_fleet(tmp_path / "fake.yaml", **NO_PREFLIGHT)
        run = fleetctl("run", "--fleet", fleet, "--duration", 600, "--no-record")
        _wait_driving(lab, run)
        run.proc.send_signal(signal.SIGKILL)
        assert run.finish()[0] == -signal.SIGKILL
        for rid, robot in lab.robots.items():
            # no command for its watchdog's 2 s, then it brakes at its deceleration to a standstill
            assert robot.wait_for(lambda r: r.watchdog_tripped and np.allclose(r.velocity(), 0.0, atol=1e-3),
                                  CEILING_S), f"{rid}: its watchdog did not stop it"
            assert robot.is_open, f"{rid} was closed: the watchdog was not what stopped it"


def test_colliding_fleet_is_refused_then_forced(tmp_path, fleetctl):
    data = yaml.safe_load(yaml.safe_dump(LAB4))
    data["avoidance"] = {"enabled": False}
    data["graph"]["R1"] = ["R2"]  # the follower drives onto a leader
    with FakeLab(data) as lab:
        fleet = lab.write_fleet(tmp_path / "collide.yaml")
        code, out = fleetctl("run", "--fleet", fleet, "--duration", 5, "--no-record").finish()
        assert code == 4, out
        assert "REFUSED" in out and "collision predicted" in out
        assert all(not r.motors_enabled for r in lab.robots.values())  # nothing moved
        record = tmp_path / "forced.mcap"
        # as long as the refused run, so the preflight predicts the same collision
        code, out = fleetctl("run", "--fleet", fleet, "--duration", 5, "--force", "--record", record).finish()
        assert code in (0, 3, 5), out  # the gate may e-stop the pair it drives together
    with record.open("rb") as f:
        events = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/fleet/events"]
    assert any(e["kind"] == "preflight_forced" for e in events)
