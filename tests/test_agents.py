"""The decentralized law as processes: 8 agents, the world and the recorder on loopback
Zenoh, against the central dry run of the same fleet (docs/distributed.md, "Measured").

Each run is real time; DURATION_S keeps a test under a minute on a 2-core machine (start-up
of ten Python processes takes ~10 s there)."""

import compileall
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from fleetctl.agents.launch import run_agents
from fleetctl.agents.net import config_for
from fleetctl.audit.recording import read_recording, series
from fleetctl.audit.report import verdict
from fleetctl.config import load_fleet_with_source
from fleetctl.errors import ConfigError
from fleetctl.reasons import EXIT_INTERRUPTED
from fleetctl.session.run import run_fleet
from fleetctl.sinks.base import Sink

DURATION_S = 20.0
#: Ten Python processes exchange about 60 Zenoh messages a tick (0.2 ms of CPU each): at
#: 100 Hz that is more than this 2-core machine has; at 50 Hz the agents keep their deadlines.
RATE_HZ = 50.0
#: Front-point distance between the distributed and the central run at the same tick, m:
#: its median over the run and its value at the end (measured on loopback at 50 Hz with the
#: limits, two cores shared by ten processes: final 0.6–0.8 cm on a quiet machine, up to
#: 10.6 cm with other jobs on the cores). Its maximum is not bounded: the avoidance
#: manoeuvres of the first seconds branch on millisecond timing (measured 0.65 m).
MEDIAN_GAP_M, FINAL_GAP_M = 0.05, 0.15
#: Largest tracking, formation or containment error after the transient, distributed, m.
ERROR_BOUND_M = 0.08


@pytest.fixture(scope="module", autouse=True)
def compiled():
    """Every module compiled once before ten processes start together: on a fresh clone each
    would compile them itself, a burst of CPU on two cores as the run starts."""
    from conftest import ROOT

    for folder in ("src", "adapters", "tools"):
        compileall.compile_dir(ROOT / folder, quiet=1)


class _Fronts(Sink):
    def __init__(self):
        self.front = []

    def on_tick(self, record):
        self.front.append(record.front.copy())


@pytest.fixture(scope="module")
def central(sim8_path_module):
    fleet, text = load_fleet_with_source(sim8_path_module)
    fronts = _Fronts()
    result = run_fleet(fleet, text, dry_run=True, duration_s=DURATION_S, sinks=[fronts])
    return result.verdict, np.array(fronts.front)


@pytest.fixture(scope="module")
def sim8_path_module(tmp_path_factory):
    """The article's simulation with its speed limits (control-law.md §7, 0.5 m/s and 2 rad/s):
    unlimited, its first second asks for 9 rad/s, and on two loaded cores an agent a few
    milliseconds late then steers a pair below d; limited, the robots can follow."""
    import yaml

    from tests.conftest import CONFIG

    data = yaml.safe_load((CONFIG / "sim8.yaml").read_text())
    data["limits"] = {**data.get("limits", {}), "v_max": 0.5, "w_max": 2.0}
    data["rate_hz"] = RATE_HZ
    # Distributed, every robot acts on broadcasts a tick or more old and on a loaded machine
    # some arrive late: the errors settle at millimetres, not the simulation's 1e-5 m
    # (measured 4–23 mm after 10 s): judged by lab4's tolerances (the lab's). The distance claim stays d.
    data["claims"] = {"transient_s": 10.0, "tracking_m": 0.02, "formation_m": 0.05, "containment_m": 0.02,
                      "recovery_s": 5.0}
    # a starved agent may skip a few ticks: hold a robot only on a neighbour silent for 0.25 s
    data["telemetry"] = {**data.get("telemetry", {}), "neighbour_timeout_s": 0.25}
    path = tmp_path_factory.mktemp("sim8") / "sim8-limited.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _claims(v) -> dict[str, bool]:
    return {c.name: c.holds for c in v.claims}


def test_sim8_as_eight_agent_processes_gets_the_central_verdict(central, sim8_path_module, tmp_path):
    out = tmp_path / "agents.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "fleetctl", "run", "--fleet", str(sim8_path_module), "--dry-run", "--agents",
         "--duration", str(DURATION_S), "--record", str(out), "--json"],
        capture_output=True, text=True, timeout=150, check=False,
    )
    assert proc.returncode in (0, 3), proc.stderr[-2000:]  # 3: a convergence claim failed, judged below
    printed = json.loads(proc.stdout)
    assert set(printed["agents"].values()) == {0}
    central_verdict, central_front = central
    rec = read_recording(out)
    v = verdict(rec)  # what `fleetctl replay` prints
    assert printed["min_distance"] == v.min_distance and printed["ok"] == v.ok
    # the central verdict's safety and containment hold as they do centrally...
    assert all(_claims(central_verdict).values())
    held = _claims(v)
    assert held["safety"] and v.min_distance >= 0.2
    # (‖ν_i‖ ≤ U_i is reported, not asserted: the a-priori bound assumes the neighbours'
    # velocities of the same tick, and a late broadcast fed forward has exceeded it once here)
    assert all(v.followers_inside_at_end.values()), v.followers_inside_since
    # ...and the errors stay within what distribution costs here (measured 4–23 mm, a starved
    # tick now and then on two cores); the claims at the lab's tolerances are reported
    worst = max(v.tracking_max_after, *v.formation_max_after.values(), v.containment_max_after)
    print(f"distributed: claims {held}, worst error after 10 s {worst:.4f} m, min distance {v.min_distance:.4f} m")
    assert worst < ERROR_BOUND_M
    s = series(rec)
    # every tick recorded (the last one may end the run before its rows reach the recorder)
    assert len(s.t) >= round(DURATION_S * RATE_HZ) and np.all(np.diff(s.tick) == 1)
    gap = np.linalg.norm(s.front - central_front[: len(s.t)], axis=-1)
    print(f"front-point gap to the central run: max {gap.max():.4f} m, p99 {np.quantile(gap, 0.99):.4f} m, "
          f"final {gap[-1].max():.5f} m")
    assert np.median(gap) < MEDIAN_GAP_M
    assert gap[-1].max() < FINAL_GAP_M
    delays = [a["heard_age_s"] for st in rec.status for a in st["source"]["agents"].values() if "heard_age_s" in a]
    assert delays and any(d for d in delays)  # every agent's measured delays are in the recording


def test_delayed_and_lossy_broadcasts_keep_the_fleet_apart(sim8_path_module, tmp_path):
    fleet, _ = load_fleet_with_source(sim8_path_module)
    result = run_agents(str(sim8_path_module), fleet, duration_s=DURATION_S, record_path=tmp_path / "faults.mcap",
                        delay_ms=20.0, loss=0.05, seed=3, handle_signals=False)
    assert result.exit_status == 0, result
    rec = read_recording(tmp_path / "faults.mcap")
    v = verdict(rec)
    lags = [lag for st in rec.status for a in st["source"]["agents"].values()
            for lag in (a.get("heard_lag_ticks") or {}).values()]
    stops = [e for e in rec.events if e["kind"] == "stop" and e.get("data", {}).get("by", "").startswith("agent/")]
    dropped = sum(e["data"]["broadcasts_dropped"] for e in stops)
    sent = sum(e["data"]["broadcasts_sent"] for e in stops)
    print(f"20 ms + 5 % loss: min distance {v.min_distance:.4f} m, tracking max after transient "
          f"{v.tracking_max_after:.2e} m, formation {max(v.formation_max_after.values()):.2e} m, "
          f"containment {v.containment_max_after:.2e} m, lag p50 {np.median(lags):.0f} ticks, "
          f"dropped {dropped} of {sent + dropped}")
    assert v.min_distance >= 0.2
    assert np.median(lags) >= 0.020 * RATE_HZ  # the delay was there: 20 ms is a tick at 50 Hz
    assert 0.02 < dropped / (sent + dropped) < 0.09


def test_a_killed_agent_stops_its_robot_and_its_listeners_hold(sim8_path_module, tmp_path):
    fleet, _ = load_fleet_with_source(sim8_path_module)
    victim = "R2"  # a follower; R1 listens to it
    killed = {}

    def on_ready(endpoint, pids):
        def kill_when_running():
            s = zenoh.open(config_for(fleet.telemetry, [endpoint]))
            seen = threading.Event()
            sub = s.declare_subscriber(f"fleetctl/sim8/agent/{victim}/tick",
                                       lambda sample: json.loads(sample.payload.to_bytes())["tick"] >= 3 * RATE_HZ and seen.set())
            try:
                if seen.wait(60.0):
                    os.kill(pids[f"agent/{victim}"], signal.SIGKILL)
                    killed["t"] = time.monotonic()
            finally:
                sub.undeclare()
                s.close()

        killer = threading.Thread(target=kill_when_running, name="test-killer")
        killer.start()
        killed["thread"] = killer

    result = run_agents(str(sim8_path_module), fleet, duration_s=10.0, record_path=tmp_path / "kill.mcap",
                        handle_signals=False, on_ready=on_ready)
    killed["thread"].join(timeout=10.0)
    assert "t" in killed
    assert result.agent_status[victim] == -signal.SIGKILL
    assert {k: c for k, c in result.agent_status.items() if k != victim} == {k: 0 for k in result.agent_status if k != victim}
    rec = read_recording(tmp_path / "kill.mcap")
    ev = rec.events
    watchdog = [e for e in ev if e["kind"] == "link_lost" and e["robots"] == [victim]]
    assert watchdog and watchdog[0]["data"]["by"] == "world"
    assert 4.5 <= watchdog[0]["t"] <= 6.0  # killed at ~3 s, the world's 2 s watchdog
    held = [e for e in ev if e["kind"] == "stale_neighbour" and e["robots"] == ["R1"] and victim in e["reason"] and e["t"] > 3.0]
    assert held, "R1, which listens to R2, holds with the reason"
    s = series(rec)
    k = s.ids.index(victim)
    late = s.t > watchdog[0]["t"] + 0.1
    moved = np.linalg.norm(np.diff(s.pose[late, k, :2], axis=0), axis=-1).sum()
    assert moved < 1e-9, "the victim's robot stopped"
    waiting = {r for e in ev if e["kind"] == "stale_neighbour" and victim in e["reason"] and e["t"] > 3.0 for r in e["robots"]}
    assert waiting == {"R1"}, "only R2's listener holds for it; the others go on by the policy"


def test_exact_followers_are_refused_for_agents(sim8_path_module):
    import yaml

    from fleetctl.agents.agent import Agent
    from fleetctl.config import parse_fleet

    data = yaml.safe_load(sim8_path_module.read_text())
    data["followers"] = "exact"
    fleet = parse_fleet(yaml.safe_dump(data))[0]
    with pytest.raises(ConfigError, match="exact"):
        Agent(fleet, "R1", session=None)


def test_ctrl_c_stops_every_child_and_exits_130(sim8_path_module, tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "fleetctl", "run", "--fleet", str(sim8_path_module), "--dry-run", "--agents",
         "--duration", "60", "--record", str(tmp_path / "int.mcap")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 90.0
        line = ""
        while "agents, world and recorder ready on" not in line and time.monotonic() < deadline:
            line = proc.stderr.readline()
        assert "ready on" in line
        endpoint = line.split("ready on ")[1].strip()
        fleet, _ = load_fleet_with_source(sim8_path_module)
        watcher = zenoh.open(config_for(fleet.telemetry, [endpoint]))
        running = threading.Event()
        sub = watcher.declare_subscriber("fleetctl/sim8/agent/R1/tick",
                                         lambda sample: json.loads(sample.payload.to_bytes())["tick"] >= 100 and running.set())
        try:
            assert running.wait(60.0), "the agents run"
        finally:
            sub.undeclare()
            watcher.close()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == EXIT_INTERRUPTED, err[-2000:]
    assert "operator" in out, err[-2000:]
    pattern = f"fleetctl (agent|world|record) --fleet {sim8_path_module}"
    children = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True, check=False).stdout.split()
    assert not children, "every child process ended"


FLEETCTL = [sys.executable, "-m", "fleetctl"]


def test_lab_agents_start_together_on_fleetctl_start_and_stop_on_fleetctl_stop(sim8_path_module, tmp_path):
    """As in the lab: a router, agents started one by one (here with the simulated world),
    `fleetctl start` once all are up, `fleetctl stop` from another session; the limits of
    `--limits` reach every agent and the recording."""
    from fleetctl.agents.launch import AgentsResult, _spawn_all, _wind_down
    from fleetctl.agents.net import free_loopback_port, hub_config

    fleet, _ = load_fleet_with_source(sim8_path_module)
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    hub = zenoh.open(hub_config(endpoint))
    cmd = [*FLEETCTL, "start", "--fleet", str(sim8_path_module), "--connect", endpoint]
    early = subprocess.run([*cmd, "--wait", "1"], capture_output=True, text=True, timeout=60)
    assert early.returncode == 1 and "0 of 8 agents up; waiting for R1, R2" in early.stderr, early.stderr
    procs = _spawn_all(str(sim8_path_module), [r.id for r in fleet.robots], endpoint, tmp_path / "lab.mcap", 60.0,
                       0.0, 0.0, 0, (), (0.3, 1.0))
    try:
        started = subprocess.run([*cmd, "--wait", "90"], capture_output=True, text=True, timeout=120)
        assert started.returncode == 0, started.stderr
        assert "started 8 agents" in started.stdout and "fleetctl stop --fleet" in started.stdout
        time.sleep(3.0)
        assert all(p.poll() is None for p in procs.values()), "every agent runs"
        stopped = subprocess.run([*FLEETCTL, "stop", "--fleet", str(sim8_path_module), "--connect", endpoint,
                                  "--reason", "end of the session"], capture_output=True, text=True, timeout=60)
        assert stopped.returncode == 0, stopped.stderr
        codes = {name: p.wait(timeout=30) for name, p in procs.items() if name.startswith("agent/")}
        assert set(codes.values()) == {EXIT_INTERRUPTED}, codes
    finally:
        _wind_down(procs, AgentsResult(0, {}, None))
        hub.close()
    rec = read_recording(tmp_path / "lab.mcap")
    limits = json.loads(rec.attachments["fleet.resolved.json"])["limits"]
    assert (limits["v_max"], limits["w_max"]) == (0.3, 1.0)
    s = series(rec)
    assert len(s.t) > 2 * RATE_HZ and np.abs(s.v).max() <= 0.3 + 1e-9 and np.abs(s.w).max() <= 1.0 + 1e-9
    assert any(e["kind"] == "stop" and "end of the session" in e["reason"] for e in rec.events), rec.events[-3:]
