"""``run --dry-run --agents``: the world, one agent per robot and a recorder, as child
processes around a Zenoh router on a loopback port; the verdict is read from the recording.

Start-up: every child declares its liveliness token when ready; once all are up, this
process puts ``<prefix>/start`` with a start instant ``START_LEAD_S`` ahead, so every
agent ticks on the same grid. Ctrl-C (or SIGTERM) puts ``<prefix>/cmd/stop``, which every
agent and the world act on; children still running after their grace time are
terminated, then killed. No child outlives this process's return.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import structlog
import zenoh

from fleetctl.agents.net import free_loopback_port, hub_config
from fleetctl.agents.wire import Keys, dumps
from fleetctl.config import Fleet
from fleetctl.reasons import EXIT_ERROR, EXIT_INTERRUPTED
from fleetctl.sinks.telemetry import fleet_prefix

log = structlog.get_logger(__name__)

#: The start instant is put this far ahead of now, s.
START_LEAD_S = 0.5
#: How long the children may take to come up, s (8 agents import numpy and zenoh on 2 cores).
READY_TIMEOUT_S = 90.0
#: After the run: agents' grace to stop, the recorder's to finish its file, s.
AGENT_GRACE_S = 10.0
RECORDER_GRACE_S = 60.0


@dataclass
class AgentsResult:
    exit_status: int
    agent_status: dict[str, int | None]
    record_path: Path | None
    detail: str = ""
    stopped_by_operator: bool = False
    children: dict[str, int] = field(default_factory=dict)  # name -> pid


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "fleetctl", *args]


def run_agents(fleet_path: str, fleet: Fleet, *, duration_s: float, record_path: Path | None,
               delay_ms: float = 0.0, loss: float = 0.0, seed: int = 0, faulty: tuple[str, ...] = (),
               handle_signals: bool = True, on_ready=None, say=lambda _l: None,
               limits: tuple[float, float] | None = None, realtime: bool = False) -> AgentsResult:
    """Run the fleet distributed on this machine; returns every agent's exit status.
    ``limits``: every robot's (v_max, w_max) override, given to the agents and the recorder;
    ``realtime``: the world and the agents on the wall clock (else in lock-step). Broadcast
    faults (``delay_ms``, ``loss``) are the wall clock's: they need ``realtime``."""
    if (delay_ms or loss) and not realtime:
        raise ValueError("broadcast delay and loss need real time: a lock-step run has none")
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    keys = Keys(fleet_prefix(fleet.telemetry, fleet.name))
    ids = [r.id for r in fleet.robots]
    hub = zenoh.open(hub_config(endpoint))
    procs: dict[str, subprocess.Popen] = {}
    stop = threading.Event()
    tmp = None
    if record_path is None:
        tmp = tempfile.TemporaryDirectory(prefix="fleetctl-agents-")
        record_path = Path(tmp.name) / "run.mcap"
    previous = {}

    def on_signal(signum, _frame):
        stop.set()

    if handle_signals and threading.current_thread() is threading.main_thread():
        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    alive: set[str] = set()
    alive_lock = threading.Lock()

    def on_token(sample):
        name = str(sample.key_expr)[len(keys.prefix) + len("/alive/"):]
        with alive_lock:
            (alive.add if sample.kind == zenoh.SampleKind.PUT else alive.discard)(name)

    token_sub = hub.liveliness().declare_subscriber(keys.alive, on_token, history=True)
    try:
        procs.update(_spawn_all(fleet_path, ids, endpoint, record_path, duration_s, delay_ms, loss, seed, faulty,
                                limits, realtime))
        wanted = {f"agent/{rid}" for rid in ids} | {f"world/{fleet.name}", f"recorder/{fleet.name}"}
        why = _wait_ready(procs, wanted, alive, alive_lock, stop)
        if why is not None:
            hub.put(keys.stop, "start-up aborted")
            return _wind_down(procs, AgentsResult(EXIT_INTERRUPTED if stop.is_set() else EXIT_ERROR, {}, None,
                                                  f"start-up failed ({why})"))
        say(f"{len(ids)} agents, world and recorder ready on {endpoint}")
        hub.put(keys.start, dumps({"t0_ns": time.time_ns() + round(START_LEAD_S * 1e9)}))
        if on_ready:
            on_ready(endpoint, {name: p.pid for name, p in procs.items()})
        return _wind_down(procs, _supervise(procs, hub, keys, stop, record_path))
    finally:
        token_sub.undeclare()
        hub.close()
        for s, h in previous.items():
            signal.signal(s, h)
        if tmp is not None:  # the caller reads the verdict from it, then calls cleanup()
            _keep_until_read.append(tmp)


def _spawn_all(fleet_path: str, ids: list[str], endpoint: str, record_path: Path, duration_s: float,
               delay_ms: float, loss: float, seed: int, faulty: tuple[str, ...],
               limits: tuple[float, float] | None, realtime: bool) -> dict[str, subprocess.Popen]:
    """The world, the recorder and one agent per robot, faults injected where asked."""
    common = ["--fleet", fleet_path, "--connect", endpoint]
    limited = [*common, "--limits", *map(repr, limits)] if limits else common
    pace = [] if realtime else ["--lockstep"]
    procs = {"world": _spawn(_cmd("world", *common, *pace)),
             "recorder": _spawn(_cmd("record", *limited, "--dry-run", "--out", str(record_path)))}
    for rid in ids:
        extra = []
        if rid in faulty or not faulty:
            if delay_ms:
                extra += ["--broadcast-delay-ms", str(delay_ms)]
            if loss:
                extra += ["--broadcast-loss", str(loss), "--seed", str(seed + ids.index(rid))]
        procs[f"agent/{rid}"] = _spawn(_cmd("agent", *limited, "--dry-run", *pace, "--robot", rid,
                                            "--duration", str(duration_s), *extra))
    return procs


def _wait_ready(procs: dict[str, subprocess.Popen], wanted: set[str], alive: set[str], alive_lock,
                stop: threading.Event) -> str | None:
    """Until every child's liveliness token is up; why not, if one exited, the operator
    stopped or READY_TIMEOUT_S passed."""
    deadline = time.monotonic() + READY_TIMEOUT_S
    while True:
        with alive_lock:
            missing = wanted - alive
        if not missing:
            return None
        dead = [name for name, p in procs.items() if p.poll() is not None]
        if dead or stop.is_set() or time.monotonic() > deadline:
            why = f"{', '.join(dead)} exited" if dead else "interrupted" if stop.is_set() else "timed out"
            return f"{why}; waiting for {sorted(missing)}"
        stop.wait(0.05)


def _supervise(procs: dict[str, subprocess.Popen], hub, keys: Keys, stop: threading.Event,
               record_path: Path) -> AgentsResult:
    """Until every agent exits (a stop from the operator is put for all of them); the result."""
    agents = {name: p for name, p in procs.items() if name.startswith("agent/")}
    interrupted, put_at = False, 0.0
    while any(p.poll() is None for p in agents.values()):
        if stop.wait(0.05):
            if not interrupted:
                interrupted, first_put = True, time.monotonic()
            if time.monotonic() - put_at >= 1.0:  # again each second: a put missed under load
                put_at = time.monotonic()
                hub.put(keys.stop, "interrupted")  # reaches every agent and the world
            if put_at - first_put > AGENT_GRACE_S:
                break
    for p in agents.values():  # an agent that heard no stop: terminated, then killed
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            if _wait(p, AGENT_GRACE_S) is None:
                p.kill()
                p.wait(timeout=5.0)
    status = {name.split("/", 1)[1]: p.returncode for name, p in agents.items()}
    result = AgentsResult(0, status, record_path, stopped_by_operator=interrupted,
                          children={n: p.pid for n, p in procs.items()})
    _wait(procs["recorder"], RECORDER_GRACE_S)
    codes = set(status.values())
    if EXIT_INTERRUPTED in codes or interrupted:
        result.exit_status = EXIT_INTERRUPTED
    elif codes - {0}:
        result.exit_status = max(codes - {0})
    if procs["recorder"].returncode not in (0, None):
        result.detail = f"recorder exited with {procs['recorder'].returncode}"
    return result


#: Temporary folders of unrecorded runs, removed by :func:`cleanup` once the verdict is read.
_keep_until_read: list = []


def cleanup() -> None:
    while _keep_until_read:
        _keep_until_read.pop().cleanup()


#: Niceness of the children where the user may raise priority (root, CAP_SYS_NICE): ten
#: real-time loops on one machine must not wait behind its other work.
CHILD_NICE = -10


def _spawn(cmd: list[str]) -> subprocess.Popen:
    # Own session: a Ctrl-C at the terminal reaches this process, which stops the run in order.
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, start_new_session=True)
    try:
        os.setpriority(os.PRIO_PROCESS, proc.pid, CHILD_NICE)
    except OSError:  # not permitted: normal priority
        pass
    return proc


def _wait(proc: subprocess.Popen, timeout_s: float) -> int | None:
    with contextlib.suppress(subprocess.TimeoutExpired):
        return proc.wait(timeout=timeout_s)
    return None


def _wind_down(procs: dict[str, subprocess.Popen], result: AgentsResult) -> AgentsResult:
    """Agents first (they stop their robots), then the recorder, then the world."""
    order = sorted(procs, key=lambda n: (n == "world", n == "recorder"))
    for name in order:
        p = procs[name]
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            if _wait(p, AGENT_GRACE_S if name != "recorder" else RECORDER_GRACE_S) is None:
                p.kill()
                p.wait(timeout=5.0)
    return result


# ------------------------------------------------------------------ the lab's start


def start_lab_agents(session, keys: Keys, ids: list[str], *, wait_s: float | None, lead_s: float = START_LEAD_S,
                     say=lambda _l: None, interrupted: threading.Event | None = None) -> int | None:
    """Wait until every robot's agent is up (its liveliness token), saying who is missing
    each second, then put the start ``lead_s`` ahead: the start instant (wall ns), or None
    if ``wait_s`` ran out or the wait was interrupted."""
    alive: set[str] = set()
    lock, changed = threading.Lock(), threading.Event()

    def on_token(sample):
        name = str(sample.key_expr)[len(keys.prefix) + len("/alive/"):]
        with lock:
            (alive.add if sample.kind == zenoh.SampleKind.PUT else alive.discard)(name)
        changed.set()

    wanted = [f"agent/{rid}" for rid in ids]
    sub = session.liveliness().declare_subscriber(keys.alive, on_token, history=True)
    try:
        give_up = None if wait_s is None else time.monotonic() + wait_s
        shown = None
        while True:
            with lock:
                missing = [w.split("/", 1)[1] for w in wanted if w not in alive]
                others = sorted(a for a in alive if not a.startswith("agent/"))
            if not missing:
                break
            if (missing, others) != shown or changed.is_set():
                shown = (missing, others)
                say(f"{len(ids) - len(missing)} of {len(ids)} agents up; waiting for {', '.join(missing)}"
                    + (f" (also up: {', '.join(others)})" if others else ""))
                changed.clear()
            if (give_up is not None and time.monotonic() > give_up) or (interrupted and interrupted.is_set()):
                return None
            changed.wait(1.0)
        t0_ns = time.time_ns() + round(lead_s * 1e9)
        session.put(keys.start, dumps({"t0_ns": t0_ns}))
        return t0_ns
    finally:
        sub.undeclare()
