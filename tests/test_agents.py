"""The decentralized law as processes: 8 agents, the world and the recorder on loopback
Zenoh (docs/distributed.md).

Lock-step runs (the default of `run --dry-run --agents`) equal the central dry run bit for
bit, whatever the host's speed. Real-time runs depend on the host: they are judged by what
holds on any host (safety, the record, every hold said), never by a timing window."""

import compileall
import json
import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
import yaml
import zenoh

from conftest import CONFIG, ROOT
from fleetctl.agents.launch import AgentsResult, _spawn_all, _wind_down, run_agents
from fleetctl.agents.net import config_for, free_loopback_port, hub_config
from fleetctl.agents.wire import decode_row
from fleetctl.agents.world import COMMAND_TIMEOUT_TICKS
from fleetctl.sinks.reading import read_recording
from fleetctl.audit.recording import series
from fleetctl.audit.report import verdict
from fleetctl.config import load_fleet_with_source
from fleetctl.errors import ConfigError
from fleetctl.reasons import EXIT_INTERRUPTED

FLEETCTL = [sys.executable, "-m", "fleetctl"]
#: Lock-step: as long as a central test run; real time: long enough for holds and avoidance.
LOCKSTEP_S, REALTIME_S = 10.0, 10.0
#: Real-time runs at 50 Hz: ten Python processes on two shared cores keep up better.
RATE_HZ = 50.0
#: How long anything here may take to come up or end (ten Python processes on two cores), s.
CEILING_S = 300.0
EXACT = ("front", "pose", "v", "w", "u", "nominal", "repulsive", "target", "stopped", "saturated")


@pytest.fixture(scope="module", autouse=True)
def compiled():
    """Every module compiled once before ten processes start together: on a fresh clone each
    would compile them itself, a burst of CPU on two cores as the run starts."""
    for folder in ("src", "adapters", "tools"):
        compileall.compile_dir(ROOT / folder, quiet=1)


@pytest.fixture(scope="module")
def sim8_limited(tmp_path_factory):
    """The article's simulation with its speed limits (control-law.md §7, 0.5 m/s and 2 rad/s)
    at RATE_HZ: a fleet a real-time run may drive."""
    data = yaml.safe_load((CONFIG / "sim8.yaml").read_text())
    data["limits"] = {**data.get("limits", {}), "v_max": 0.5, "w_max": 2.0}
    data["rate_hz"] = RATE_HZ
    path = tmp_path_factory.mktemp("sim8") / "sim8-limited.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _run(*args, timeout=CEILING_S):
    return subprocess.run([*FLEETCTL, *args], capture_output=True, text=True, timeout=timeout, check=False)


def _differences(a, b) -> dict[str, int]:
    """Per field, how many numbers of two recordings differ (NaN equals NaN)."""
    out = {}
    for key in EXACT:
        x, y = getattr(a, key), getattr(b, key)
        same = (x == y) | (np.isnan(x) & np.isnan(y)) if x.dtype.kind == "f" else x == y
        out[key] = int((~same).sum())
    return out


def _lockstep_equals_central(fleet_path, duration_s, tmp_path):
    central, agents = tmp_path / "central.mcap", tmp_path / "agents.mcap"
    done = _run("run", "--fleet", str(fleet_path), "--dry-run", "--duration", str(duration_s), "--record", str(central))
    assert done.returncode in (0, 3), done.stderr[-2000:]
    dist = _run("run", "--fleet", str(fleet_path), "--dry-run", "--agents", "--duration", str(duration_s),
                "--record", str(agents), "--json")
    assert dist.returncode == done.returncode, dist.stderr[-2000:]
    printed = json.loads(dist.stdout)
    assert set(printed["agents"].values()) == {0}
    a, b = series(read_recording(central)), series(read_recording(agents))
    assert len(b.tick) == len(a.tick) == round(duration_s * 100) + 1 and np.all(np.diff(b.tick) == 1)
    assert _differences(a, b) == {key: 0 for key in EXACT}
    va, vb = verdict(read_recording(central)), verdict(read_recording(agents))
    assert (vb.min_distance, vb.ok, vb.max_u) == (va.min_distance, va.ok, va.max_u)
    again = _run("replay", str(agents), "--recompute")
    assert "identical to the recorded ones, bit for bit" in again.stdout, again.stdout[-2000:]
    return a


def test_lockstep_agents_equal_the_central_dry_run_bit_for_bit(tmp_path):
    """sim8 as it is (no limits, 100 Hz): every number of every tick, and recompute agrees."""
    s = _lockstep_equals_central(CONFIG / "sim8.yaml", LOCKSTEP_S, tmp_path)
    assert np.isfinite(s.front).all()


@pytest.mark.soak
def test_lockstep_sim8_for_its_72_s_equals_the_central_dry_run(tmp_path):
    _lockstep_equals_central(CONFIG / "sim8.yaml", 72.0, tmp_path)


def _speed_jumps(rec, s, fleet) -> dict[str, float]:
    """Per robot, the largest wheel-axis displacement between consecutive recorded poses
    beyond what v_max allows over the time between their captures, m (0: none)."""
    captured = np.array([rec.frames[k]["capture_ns"] for k in s.tick]) * 1e-9
    out = {}
    for j, rid in enumerate(s.ids):
        ok = np.isfinite(s.pose[:, j, :2]).all(axis=1)
        p, t = s.pose[ok, j, :2], captured[ok]
        step = np.hypot(*np.diff(p, axis=0).T)
        allowed = fleet.limit(fleet.robot(rid), "v_max") * np.diff(t) + 1e-9
        out[rid] = float(np.max(step - allowed, initial=0.0))
    return out


def _holds_said(rec, s) -> list[str]:
    """Robots held at some tick without a hold event naming them at or before it."""
    said = {}
    for e in rec.events:
        if e["kind"] not in ("start", "stop", "resume", "command_ignored"):
            for r in e.get("robots") or s.ids:
                said.setdefault(r, e["t"])
    return [rid for j, rid in enumerate(s.ids)
            if s.stopped[:, j].any() and said.get(rid, np.inf) > s.t[np.argmax(s.stopped[:, j])] + 1e-9]


def _check_realtime(fleet_path, record):
    fleet, _ = load_fleet_with_source(fleet_path)
    rec = read_recording(record)
    s, v = series(rec), verdict(rec)
    assert v.min_distance >= fleet.avoidance.d, v.min_distance
    jumps = _speed_jumps(rec, s, fleet)
    assert max(jumps.values()) == 0.0, jumps
    assert not _holds_said(rec, s), "a robot was held without saying why"
    return rec, s, v


def test_realtime_agents_keep_the_fleet_apart_and_record_only_what_happened(sim8_limited, tmp_path):
    out = tmp_path / "rt.mcap"
    proc = _run("run", "--fleet", str(sim8_limited), "--dry-run", "--agents", "--realtime", "--duration",
                str(REALTIME_S), "--record", str(out), "--json")
    assert proc.returncode in (0, 3), proc.stderr[-2000:]  # 3: a convergence claim, not safety (below)
    assert set(json.loads(proc.stdout)["agents"].values()) == {0}
    rec, s, _ = _check_realtime(sim8_limited, out)
    assert np.all(np.diff(s.tick) == 1)
    delays = [a["heard_age_s"] for st in rec.status for a in st["source"]["agents"].values() if "heard_age_s" in a]
    assert delays and any(d for d in delays)  # every agent's measured delays are in the recording


def _busy_cores():
    """One bounded busy loop per core; each ends by itself after CEILING_S at the latest."""
    code = f"import time\nend = time.monotonic() + {CEILING_S}\nwhile time.monotonic() < end: pass"
    return [subprocess.Popen([sys.executable, "-c", code]) for _ in range(os.cpu_count() or 2)]


@pytest.mark.soak
def test_on_a_loaded_machine_realtime_runs_stay_safe_and_say_who_is_held(sim8_limited, tmp_path):
    """Every core busy: the distributed and the central real-time sim8 with the article's
    limits keep d, record no robot in two places, and say why every held robot is held."""
    busy = _busy_cores()
    try:
        out = tmp_path / "agents.mcap"
        proc = _run("run", "--fleet", str(sim8_limited), "--dry-run", "--agents", "--realtime", "--duration",
                    str(REALTIME_S), "--record", str(out))
        assert proc.returncode in (0, 3), proc.stderr[-2000:]
        _check_realtime(sim8_limited, out)
        central = tmp_path / "central.mcap"
        proc = _run("run", "--fleet", str(sim8_limited), "--dry-run", "--realtime", "--duration", str(REALTIME_S),
                    "--record", str(central))
        assert proc.returncode in (0, 3), proc.stderr[-2000:]
        _check_realtime(sim8_limited, central)
    finally:
        for p in busy:
            p.kill()
            p.wait()


def test_delayed_and_lossy_broadcasts_keep_the_fleet_apart(sim8_limited, tmp_path):
    fleet, _ = load_fleet_with_source(sim8_limited)
    result = run_agents(str(sim8_limited), fleet, duration_s=REALTIME_S, record_path=tmp_path / "faults.mcap",
                        delay_ms=20.0, loss=0.05, seed=3, handle_signals=False, realtime=True)
    assert result.exit_status == 0, result
    rec, _, v = _check_realtime(sim8_limited, tmp_path / "faults.mcap")
    lags = [lag for st in rec.status for a in st["source"]["agents"].values()
            for lag in (a.get("heard_lag_ticks") or {}).values()]
    stops = [e for e in rec.events if e["kind"] == "stop" and e.get("data", {}).get("by", "").startswith("agent/")]
    dropped = sum(e["data"]["broadcasts_dropped"] for e in stops)
    sent = sum(e["data"]["broadcasts_sent"] for e in stops)
    print(f"20 ms + 5 % loss: min distance {v.min_distance:.4f} m, lag p50 {np.median(lags):.0f} ticks, "
          f"dropped {dropped} of {sent + dropped}")
    assert np.median(lags) >= 0.020 * RATE_HZ  # the delay was there: 20 ms is a tick at 50 Hz
    assert 0.02 < dropped / (sent + dropped) < 0.09


def test_broadcast_faults_are_refused_in_lockstep(sim8_limited):
    fleet, _ = load_fleet_with_source(sim8_limited)
    with pytest.raises(ValueError, match="real time"):
        run_agents(str(sim8_limited), fleet, duration_s=1.0, record_path=None, delay_ms=20.0, handle_signals=False)


def _when_ticking(fleet, endpoint, robot: str, tick: int, then) -> threading.Thread:
    """A thread that calls ``then()`` once ``robot``'s agent has sent its row of ``tick``."""
    def watch():
        s = zenoh.open(config_for(fleet.telemetry, [endpoint]))
        seen = threading.Event()
        ids = [r.id for r in fleet.robots]
        sub = s.declare_subscriber(f"fleetctl/sim8/agent/{robot}",
                                   lambda sample: decode_row(sample.payload.to_bytes(), ids)["tick"] >= tick and seen.set())
        try:
            if seen.wait(CEILING_S):
                then()
        finally:
            sub.undeclare()
            s.close()

    thread = threading.Thread(target=watch, name="test-watch")
    thread.start()
    return thread


def test_a_killed_agent_stops_its_robot_and_its_listeners_hold(sim8_limited, tmp_path):
    """Lock-step: the world no longer waits for a dead agent, its robot stops after the
    command timeout, the robot listening to it holds and says why, the others go on."""
    fleet, _ = load_fleet_with_source(sim8_limited)
    victim = "R2"  # a follower; R1 listens to it
    watchers = []

    def on_ready(endpoint, pids):
        watchers.append(_when_ticking(fleet, endpoint, victim, 150,
                                      lambda: os.kill(pids[f"agent/{victim}"], signal.SIGKILL)))

    result = run_agents(str(sim8_limited), fleet, duration_s=10.0, record_path=tmp_path / "kill.mcap",
                        handle_signals=False, on_ready=on_ready)
    watchers[0].join(timeout=CEILING_S)
    assert result.agent_status[victim] == -signal.SIGKILL
    assert {k: c for k, c in result.agent_status.items() if k != victim} == {k: 0 for k in result.agent_status if k != victim}
    rec = read_recording(tmp_path / "kill.mcap")
    s = series(rec)
    k = s.ids.index(victim)
    sent = np.flatnonzero(np.isfinite(s.v[:, k]))  # the ticks whose row the victim sent
    last = int(sent[-1])
    assert last >= 150 and np.array_equal(sent, np.arange(last + 1)), "its rows end where it died"
    assert np.isnan(s.v[last + 1:, k]).all() and np.isfinite(s.pose[last + 1:, k]).all(), \
        "the rows it did not send are missing, its poses the world's"
    still = s.pose[last + 1 + COMMAND_TIMEOUT_TICKS + 1:, k]
    assert len(still) and np.ptp(still, axis=0).max() == 0.0, "its robot stopped after the command timeout"
    timeout = [e for e in rec.events if e["kind"] == "link_lost" and e["robots"] == [victim]]
    assert timeout and timeout[0]["data"]["by"] == "world"
    assert timeout[0]["t"] <= s.t[last] + (COMMAND_TIMEOUT_TICKS + 2) / RATE_HZ + 1e-9
    waiting = {r for e in rec.events if e["kind"] == "stale_neighbour" and victim in e["reason"] for r in e["robots"]}
    assert waiting == {"R1"}, "only R2's listener holds for it, and says so; the others go on"
    assert not _holds_said(rec, s)


def test_exact_followers_are_refused_for_agents(sim8_limited):
    from fleetctl.agents.agent import Agent
    from fleetctl.config import parse_fleet

    data = yaml.safe_load(sim8_limited.read_text())
    data["followers"] = "exact"
    fleet = parse_fleet(yaml.safe_dump(data))[0]
    with pytest.raises(ConfigError, match="exact"):
        Agent(fleet, "R1", session=None)


def _line(stream, needle: str) -> str:
    """The first line of a child's stream that holds ``needle`` (the stream's end: '')."""
    for line in stream:
        if needle in line:
            return line
    return ""


def test_ctrl_c_stops_every_child_and_exits_130(sim8_limited, tmp_path):
    proc = subprocess.Popen([*FLEETCTL, "run", "--fleet", str(sim8_limited), "--dry-run", "--agents",
                             "--duration", "600", "--record", str(tmp_path / "int.mcap")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = _line(proc.stderr, "agents, world and recorder ready on")
        assert line, "the run came up"
        fleet, _ = load_fleet_with_source(sim8_limited)
        running = threading.Event()
        _when_ticking(fleet, line.split("ready on ")[1].strip(), "R1", 100, running.set).join(CEILING_S)
        assert running.is_set(), "the agents run"
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=CEILING_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == EXIT_INTERRUPTED, err[-2000:]
    assert "operator" in out, err[-2000:]
    pattern = f"fleetctl (agent|world|record) --fleet {sim8_limited}"
    children = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True, check=False).stdout.split()
    assert not children, "every child process ended"


def test_lab_agents_start_together_on_fleetctl_start_and_stop_on_fleetctl_stop(sim8_limited, tmp_path):
    """As in the lab: a router, agents started one by one (here with the simulated world, on
    the wall clock), `fleetctl start` once all are up, `fleetctl stop` from another session;
    the limits of `--limits` reach every agent and the recording."""
    fleet, _ = load_fleet_with_source(sim8_limited)
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    hub = zenoh.open(hub_config(endpoint))
    cmd = ["start", "--fleet", str(sim8_limited), "--connect", endpoint]
    early = _run(*cmd, "--wait", "1")
    assert early.returncode == 1 and "0 of 8 agents up; waiting for R1, R2" in early.stderr, early.stderr
    procs = _spawn_all(str(sim8_limited), [r.id for r in fleet.robots], endpoint, tmp_path / "lab.mcap", 600.0,
                       0.0, 0.0, 0, (), (0.3, 1.0), realtime=True)
    try:
        started = _run(*cmd, "--wait", str(CEILING_S))
        assert started.returncode == 0, started.stderr
        assert "started 8 agents" in started.stdout and "fleetctl stop --fleet" in started.stdout
        running = threading.Event()
        _when_ticking(fleet, endpoint, "R1", 2 * RATE_HZ, running.set).join(CEILING_S)
        assert running.is_set() and all(p.poll() is None for p in procs.values()), "every agent runs"
        stopped = _run("stop", "--fleet", str(sim8_limited), "--connect", endpoint, "--reason", "end of the session")
        assert stopped.returncode == 0, stopped.stderr
        codes = {name: p.wait(timeout=CEILING_S) for name, p in procs.items() if name.startswith("agent/")}
        assert set(codes.values()) == {EXIT_INTERRUPTED}, codes
    finally:
        _wind_down(procs, AgentsResult(0, {}, None))
        hub.close()
    rec = read_recording(tmp_path / "lab.mcap")
    limits = json.loads(rec.attachments["fleet.resolved.json"])["limits"]
    assert (limits["v_max"], limits["w_max"]) == (0.3, 1.0)
    s = series(rec)
    assert len(s.t) > 2 * RATE_HZ and np.nanmax(np.abs(s.v)) <= 0.3 + 1e-9 and np.nanmax(np.abs(s.w)) <= 1.0 + 1e-9
    assert any(e["kind"] == "stop" and "end of the session" in e["reason"] for e in rec.events), rec.events[-3:]
