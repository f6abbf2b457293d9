"""Lab day over the real protocols: config/lab4.yaml driven by fleetctl over NatNet and ARIA
against the fake lab (emulated AmigoBots, a Motive-like streamer with noise and latency),
as an operator runs it: start-up lines, progress line, console keys, the event table."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner
from conftest import CEILING_S
from structlog.testing import capture_logs

from fleetctl.sinks.reading import read_recording
from fleetctl.cli.app import main
from fleetctl.cli.console import Console
from fleetctl.cli.progress import EventTable, Progress
from fleetctl.config import parse_fleet
from fleetctl.reasons import End, EventKind, Hold
from fleetctl.session.run import run_fleet
from fleetctl.sinks.base import Sink
from tools.fakelab import FakeLab

ROOT = Path(__file__).resolve().parents[1]
LAB4 = yaml.safe_load((ROOT / "config" / "lab4.yaml").read_text())
#: OptiTrack-like imperfections: 0.5 mm and 3 mrad of noise, 10 ms more network latency.
REALISTIC = {"position_noise_m": 0.0005, "heading_noise_rad": 0.003, "network_delay_s": 0.01}


@pytest.mark.soak  # 40 s in real time after a 40 s preflight: `pytest -m soak`, as .ci/run does
def test_lab4_over_the_fake_lab_with_noise_holds_its_lab_claims(tmp_path):
    record = tmp_path / "lab.mcap"
    with FakeLab(LAB4, mocap=REALISTIC) as lab:
        fleet_file = lab.write_fleet(tmp_path / "lab4.yaml")
        result = CliRunner().invoke(main, ["run", "--fleet", str(fleet_file), "--duration", "40", "--json",
                                           "--record", str(record)])
        # whatever happened, every robot was stopped and its link closed at the end
        for rid, robot in lab.robots.items():
            assert robot.wait_for(lambda r: not r.is_open and r.velocity() == (0.0, 0.0), CEILING_S), rid
    out = json.loads(result.stdout)
    assert out["end"] == "duration" and not out["partial"] and out["duration_s"] >= 40.0
    assert result.exit_code == (0 if out["ok"] else 3), result.output
    claims = {c["name"]: c["holds"] for c in out["claims"]}
    assert claims["safety"] and claims["bounded controls"] and out["min_distance"] >= LAB4["avoidance"]["d"]
    tracking = next(c for c in out["claims"] if c["name"] == "tracking")
    assert f"< {LAB4['claims']['tracking_m']:g} m" in tracking["detail"]  # the lab's tolerance, not 1 mm
    if not out["ok"]:  # only a stalled host may cost the convergence claims, and the run must say so
        stalls = [e for e in read_recording(record).events
                  if e["kind"] == "hold_all" and e["cause"] in (Hold.OVERRUN, Hold.NO_POSES)]
        assert stalls, result.output
    # what the operator read at start: the preflight's verdict, the mocap, every robot
    err = result.stderr
    assert "SAFE for the lab" in err and "predicted errors after the transient" in err
    assert "mocap: Motive" in err and "NatNet 3.0" in err and "bodies amigo1=1" in err
    for rid in ("R1", "R2", "R3", "R4"):
        line = next(x for x in err.splitlines() if x.startswith(f"robot {rid}:"))
        assert "connected" in line and "battery" in line and "20 setpoints/s of the 23.3" in line


class Cues(Sink):
    """Runs ``step(rec)`` every tick: a test's script of faults and keys, in run time."""

    def __init__(self, step):
        self.step = step

    def on_tick(self, rec) -> None:
        self.step(rec)


def test_a_hidden_body_and_a_dropped_link_show_on_the_progress_line_and_in_the_table(tmp_path):
    read_fd, write_fd = os.pipe()
    lines: list[str] = []
    with FakeLab(LAB4) as lab:
        fleet = parse_fleet(yaml.safe_dump(lab.fleet_data()), "<fake lab>")[0]
        table = EventTable()
        console = Console(fd=read_fd)
        progress = Progress(30.0, keys=console.keys, tty=False, interval_s=0.0,
                            echo=lambda text, nl: lines.append(text))
        script = {"hidden": False, "shown": False, "dropped": False, "resumed": False, "stopped": False}

        def step(rec) -> None:
            if rec.t >= 1.0 and not script["hidden"]:
                script["hidden"] = lab.command("hide R2") == "ok"
            elif rec.t >= 1.5 and not script["shown"]:
                script["shown"] = lab.command("show R2") == "ok"
            elif rec.t >= 2.5 and not script["dropped"]:
                script["dropped"] = lab.command("drop R3 0.5") == "ok"
            elif script["dropped"] and not script["resumed"] and "r: resume R3" in console.keys():
                script["resumed"] = os.write(write_fd, b"r") == 1  # the operator's key
            elif script["resumed"] and Hold.LINK_LOST not in rec.holds.robot.get("R3", ()) and not script["stopped"]:
                script["stopped"] = os.write(write_fd, b"q") == 1

        said: list[str] = []
        with capture_logs() as logs, console:
            result = run_fleet(fleet, dry_run=False, duration_s=30.0, say=said.append,
                               on_loop=lambda loop: console.attach(loop.commands),
                               sinks=[table, console, progress, Cues(step)])
    os.close(read_fd)
    os.close(write_fd)
    assert all(script.values()), script
    assert result.ending.end is End.OPERATOR and "console key 'q'" in result.ending.detail
    assert result.verdict.duration_s < 30.0
    # the progress line counted the held robot and said why, and offered the resume key
    # (or none moving, while a loaded host's stall holds them all: the line says that too)
    assert any("R2 stale_pose" in x and ("moving 3/4" in x or "all held: " in x) for x in lines)
    assert any("R3 link_lost" in x and "r: resume R3" in x for x in lines)
    assert all(x.endswith("q: stop]") for x in lines)
    # holds and stops logged as warnings; the operator's confirmation recorded
    warned = {(e["event"], tuple(e["robots"])) for e in logs if e["log_level"] in ("warning", "error")
              and "robots" in e}
    assert ("stale_pose", ("R2",)) in warned and ("link_lost", ("R3",)) in warned
    kinds = [(e.kind, e.robots) for e in table.rows]
    assert (Hold.STALE_POSE, ("R2",)) in kinds and (Hold.LINK_LOST, ("R3",)) in kinds
    assert (EventKind.OPERATOR_RESUME, ("R3",)) in kinds
    text = table.format()
    assert "stale_pose" in text and "link_lost" in text and "operator_resume" in text
    # the start-up lines: the mocap and each robot
    assert any(x.startswith("mocap: Motive") for x in said)
    assert sum(x.startswith("robot R") for x in said) == 4


def test_an_operator_stop_says_so_and_labels_the_figures_partial(sim8_path, tmp_path, fleetctl):
    record = tmp_path / "stopped.mcap"
    run = fleetctl("run", "--fleet", sim8_path, "--dry-run", "--realtime", "--record", record, "--duration", 600,
                   "--limits", "0.5", "2.0", stdin=subprocess.DEVNULL)
    run.wait_line(r"^t = .* moving \d/8")  # the progress line says the loop runs
    run.proc.send_signal(signal.SIGINT)
    code, out = run.finish()
    assert code == 130, out
    assert "stopped by the operator at t = " in out and "every robot commanded to stop" in out
    assert "PARTIAL run" in out and "verdict of the partial run:" in out
    # the table lists what the run recorded: nothing but, on a loaded host, overrun holds
    events = [e for e in read_recording(record).events if e["kind"] not in ("start", "stop", "preflight")]
    assert all(e["cause"] == "overrun" for e in events), events
    assert ("safety events: none" in out) == (not events), out


@pytest.mark.parametrize("keys", [b"q"])
def test_the_console_stop_key_ends_the_run_as_an_operator_stop(keys, sim8_path):
    from fleetctl.config import load_fleet

    fleet = load_fleet(sim8_path)
    read_fd, write_fd = os.pipe()
    console = Console(fd=read_fd)
    pressed = []

    def step(rec) -> None:
        if rec.t >= 0.2 and not pressed:
            pressed.append(os.write(write_fd, keys))

    with console:
        result = run_fleet(fleet, dry_run=True, realtime=True, duration_s=20.0,
                           on_loop=lambda loop: console.attach(loop.commands),
                           sinks=[console, Cues(step)], handle_signals=False, force=True)
    os.close(read_fd)
    os.close(write_fd)
    assert result.ending.end is End.OPERATOR
    assert result.verdict.duration_s < 10.0


def test_a_hold_is_excused_for_recovery_s_and_only_when_the_fleet_file_says_so(lab4_path):
    """Errors that grow while robots are held count, unless claims.recovery_s excuses the
    time until that long after the hold; the verdict says how long it excused."""
    import numpy as np

    from fleetctl.config import load_fleet
    from fleetctl.control.geometry import pairwise_distances
    from fleetctl.records import RunInfo, TickRecord
    from fleetctl.sinks.verdict import Metrics

    fleet = load_fleet(lab4_path)
    # R1, the follower, inside the triangle of the leaders R2, R3, R4
    front = np.array([[0.3, -1.0], [-0.3, -1.2], [0.3, -0.6], [0.9, -1.2]])

    def verdict(recovery_s, ticks=2001):
        claims = fleet.claims.model_copy(update={"recovery_s": recovery_s})
        m = Metrics(claims=claims)
        m.on_start(RunInfo.of(fleet, "", ("sim", "sim"), True, 0))
        for k in range(ticks):  # 20 s at 100 Hz; a hold from 12 to 13 s, 10 cm of error during it
            t = k * 0.01
            held = 12.0 <= t < 13.0
            err = 0.1 if 12.0 <= t < 16.0 else 0.001
            target = front - [err, 0.0]
            n = len(front)
            m.on_tick(TickRecord(
                tick=k, t=t, t_ns=k * 10_000_000, ref_p=np.zeros(2), ref_v=np.zeros(2), pose=np.zeros((n, 3)),
                pose_valid=np.ones(n, bool), pose_age_s=np.zeros(n), front=front, distances=pairwise_distances(front),
                target=target, nominal=np.zeros((n, 2)), repulsive=np.zeros((n, 2)), u=np.zeros((n, 2)),
                v=np.zeros(n), w=np.zeros(n), saturated=np.zeros(n, bool), stopped=np.full(n, held),
                lateness_s=0.0, compute_s=0.0))
        return m.verdict()

    strict, excused = verdict(None), verdict(5.0)
    assert abs(strict.tracking_max_after - 0.1) < 1e-9 and not strict.ok
    assert abs(excused.tracking_max_after - 0.001) < 1e-9 and excused.ok, [c.detail for c in excused.claims]
    assert excused.holds == 1 and abs(excused.recovery_excused_s - 6.0) < 0.02  # 12 s to 13 + 5 s
    assert "6.0 s of recovery after 1 hold" in next(c for c in excused.claims if c.name == "tracking").detail
    # a run that ends inside the recovery (at 14 s, the error still 10 cm): its final errors
    # are shown and not judged; without recovery_s they are
    ends_recovering, ends_strict = verdict(5.0, ticks=1401), verdict(None, ticks=1401)
    assert ends_recovering.final_in_recovery and abs(ends_recovering.tracking_final - 0.1) < 1e-9
    assert ends_recovering.ok, [c.detail for c in ends_recovering.claims]
    assert "final (in recovery from a hold: not judged)" in ends_recovering.claims[0].detail
    assert not ends_strict.final_in_recovery and not ends_strict.ok
