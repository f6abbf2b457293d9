"""Agents on loopback: agent-to-agent delay, how many agents at 100 Hz this machine holds,
and what each process of a distributed run costs.

    .venv/bin/python -m benchmarks.bench_agents                # sim8, then 2..12 agents
    .venv/bin/python -m benchmarks.bench_agents --sizes 4 8 --duration 10
    .venv/bin/python -m benchmarks --only agents               # the cost (:func:`fleet_cost`)

Each size runs ``run --dry-run --agents`` (world, agents, recorder as processes around one
Zenoh router). Delay: a neighbour's broadcast from its publication to its arrival (both
stamped on this host's wall clock), as every agent measured it. An agent "holds" 100 Hz
when it skipped no tick and its lateness stayed below a period at the 99th percentile.
Larger fleets than sim8 add followers listening to the three secondary leaders.

Cost: ``run --dry-run --agents --realtime`` as a child process; every process's CPU (user +
system, all threads, from /proc, the recorder's writer process included) over a window
that starts a second after the start message and ends before the last tick, so start-up
and the end cancel; per tick of the grid (window × rate). The launcher's share is the Zenoh
router. Then, over another window, the messages put per tick, counted by a subscriber to
every key (a window of its own: its deliveries would weigh on the router's CPU). Beside
it, the central ``run --dry-run --realtime`` on the same fleet: its process CPU (loop,
recorder and writer) per tick, a long run less a short one.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml
import zenoh

from fleetctl.agents.launch import run_agents
from fleetctl.sinks.reading import read_recording
from fleetctl.audit.recording import series
from fleetctl.config import parse_fleet
from fleetctl.agents.net import config_for
from fleetctl.sinks.telemetry import fleet_prefix

ROOT = Path(__file__).resolve().parents[1]


def fleet_of(size: int) -> dict:
    """sim8 cut down to ``size`` robots (leaders first kept), or grown with followers."""
    data = yaml.safe_load((ROOT / "config" / "sim8.yaml").read_text())
    if size < 8:
        keep = {"R8", "R5", "R6", "R7", "R1", "R2", "R3", "R4"}
        order = ["R8", "R5", "R6", "R7", "R1", "R2", "R3", "R4"][:size]
        keep = set(order)
        data["robots"] = [r for r in data["robots"] if r["id"] in keep]
        graph = {}
        for rid, edges in data["graph"].items():
            if rid not in keep:
                continue
            if isinstance(edges, dict):
                graph[rid] = edges
            else:
                kept = [e for e in edges if e in keep]
                graph[rid] = kept or ["R8"]
        data["graph"] = graph
        data["sim"]["initial"] = {k: v for k, v in data["sim"]["initial"].items() if k in keep}
    for k in range(9, size + 1):
        rid = f"F{k}"
        data["robots"].insert(0, {"id": rid, "role": "follower"})
        data["graph"][rid] = ["R5", "R6", "R7"]
        angle = 2 * np.pi * k / 12
        data["sim"]["initial"][rid] = {"front": [round(3.5 * np.cos(angle), 3), round(3.5 * np.sin(angle), 3)],
                                       "theta": 0.0}
    data["name"] = f"bench{size}"
    return data


def run_size(size: int, duration: float, folder: Path) -> dict:
    data = fleet_of(size)
    path = folder / f"bench{size}.yaml"
    path.write_text(yaml.safe_dump(data))
    fleet = parse_fleet(path.read_text(), str(path))[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.monotonic()
    result = run_agents(str(path), fleet, duration_s=duration, record_path=folder / f"bench{size}.mcap",
                        handle_signals=False, realtime=True)
    wall = time.monotonic() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    rec = read_recording(folder / f"bench{size}.mcap")
    s = series(rec)
    stops = [e["data"] for e in rec.events if e["kind"] == "stop" and e.get("data", {}).get("by", "").startswith("agent/")]
    skipped = sum(d.get("skipped", 0) for d in stops)
    ticks = sum(d.get("ticks", 0) for d in stops)
    p50 = [d["delay_ms_p50"] for d in stops if "delay_ms_p50" in d]
    p99 = [d["delay_ms_p99"] for d in stops if "delay_ms_p99" in d]
    lat99 = float(np.quantile(s.lateness_s, 0.99)) * 1e3
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    return {
        "agents": size, "status": result.exit_status, "ticks": ticks, "skipped": skipped,
        "delay_ms_p50": float(np.median(p50)) if p50 else float("nan"),
        "delay_ms_p99": float(np.max(p99)) if p99 else float("nan"),
        "lateness_ms_p99": lat99, "cpu_cores": cpu / wall, "holds": skipped == 0 and lat99 < 10.0,
    }


# ------------------------------------------------------------------ process CPU per tick

CLK_TCK = os.sysconf("SC_CLK_TCK")


def _stat(pid: int) -> list[str] | None:
    """Fields of /proc/<pid>/stat after the command name (state first), or None once gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text[text.rindex(")") + 2:].split()


def process_cpu_s(pid: int) -> float:
    """User + system CPU of one process (every thread), s; 0 once it is gone."""
    f = _stat(pid)
    return 0.0 if f is None else (int(f[11]) + int(f[12])) / CLK_TCK


def children_of(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            f = _stat(int(entry.name))
            if f is not None and int(f[1]) == pid:
                out.append(int(entry.name))
    return out


def tree_cpu_s(pid: int) -> float:
    """A process's CPU and its live descendants' (the recorder's writer process), s."""
    return process_cpu_s(pid) + sum(tree_cpu_s(c) for c in children_of(pid))


def cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    except OSError:
        return []


def role_of(argv: list[str]) -> str | None:
    """``agent/<id>``, ``world`` or ``recorder`` for a child of ``run --agents``."""
    if "agent" in argv and "--robot" in argv:
        return f"agent/{argv[argv.index('--robot') + 1]}"
    return "world" if "world" in argv else "recorder" if "record" in argv else None


def _children(launcher: subprocess.Popen, size: int, give_up_s: float = 60.0) -> dict[str, int]:
    """Role → pid of the launcher's children, once all ``size + 2`` are spawned."""
    deadline = time.monotonic() + give_up_s
    while time.monotonic() < deadline and launcher.poll() is None:
        roles = {role_of(cmdline(c)): c for c in children_of(launcher.pid)}
        roles.pop(None, None)
        if len(roles) == size + 2:
            return roles
        time.sleep(0.02)
    raise RuntimeError("the run's children did not come up")


class _Counter:
    """Messages and bytes per key (robot ids folded into ``*``) while subscribed, and the
    span of grid ticks the agents' messages covered (delivery may lag on a busy host)."""

    def __init__(self, prefix: str, ids):
        self.prefix, self.ids = prefix, set(ids)
        self.messages: dict[str, int] = {}
        self.bytes = 0
        self.ticks: set[int] = set()

    def __call__(self, sample) -> None:
        parts = str(sample.key_expr)[len(self.prefix) + 1:].split("/")
        key = "/".join("*" if p in self.ids else p for p in parts)
        data = sample.payload.to_bytes()
        self.messages[key] = self.messages.get(key, 0) + 1
        self.bytes += len(data)
        if key == "agent/*" and len(data) >= _TICK_AT + 8:
            self.ticks.add(int.from_bytes(data[_TICK_AT:_TICK_AT + 8], "little", signed=True))

    def span(self) -> int:
        return max(self.ticks) - min(self.ticks) + 1 if self.ticks else 0


#: Where an agent's message holds its tick (docs/distributed.md): after version, flags, robot.
_TICK_AT = 4


def agents_cpu(size: int, warm_s: float, window_s: float, count_s: float, folder: Path) -> dict:
    """One real-time ``run --dry-run --agents`` of ``size`` robots: each process's CPU per
    tick over ``window_s`` after ``warm_s`` (so start-up and the end are left out), then
    the messages put per tick over ``count_s`` (a subscriber of its own, so that its
    deliveries do not weigh on the CPU window)."""
    path, fleet = limited_fleet(size, folder)
    rate = fleet.rate_hz
    duration = warm_s + window_s + count_s + 1.0
    out = folder / f"agents{size}.mcap"
    launcher = subprocess.Popen([sys.executable, "-m", "fleetctl", "run", "--fleet", str(path), "--dry-run", "--agents",
                                 "--realtime", "--duration", str(duration), "--record", str(out)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        roles = _children(launcher, size)
        argv = cmdline(roles["world"])
        endpoint = argv[argv.index("--connect") + 1]
        prefix = fleet_prefix(fleet.telemetry, fleet.name)
        session = zenoh.open(config_for(fleet.telemetry, [endpoint]))
        try:
            t0 = _wait_start(session, prefix)
            _sleep_until_wall(t0 + warm_s)
            before = {role: tree_cpu_s(pid) for role, pid in roles.items()} | {"router": process_cpu_s(launcher.pid)}
            _sleep_until_wall(t0 + warm_s + window_s)
            after = {role: tree_cpu_s(pid) for role, pid in roles.items()} | {"router": process_cpu_s(launcher.pid)}
            counter = _Counter(prefix, [r.id for r in fleet.robots])
            sub = session.declare_subscriber(f"{prefix}/**", counter)
            _sleep_until_wall(t0 + warm_s + window_s + count_s)
            sub.undeclare()
        finally:
            session.close()
        launcher.wait(timeout=300)
    finally:
        if launcher.poll() is None:
            launcher.terminate()
            launcher.wait(timeout=30)
    ticks = window_s * rate
    cpu_ms = {role: (after[role] - before[role]) / ticks * 1e3 for role in after}
    return {"cpu_ms_per_tick": cpu_ms, "cores": sum(after[r] - before[r] for r in after) / window_s,
            "messages_per_tick": {k: v / max(1, counter.span()) for k, v in sorted(counter.messages.items())},
            "bytes_per_tick": counter.bytes / max(1, counter.span()), **_held(out)}


def _wait_start(session, prefix: str, give_up_s: float = 120.0) -> float:
    """The run's start instant (wall s), from its ``<prefix>/start``."""
    got, started = [], threading.Event()

    def on_start(sample):
        got.append(json.loads(sample.payload.to_bytes())["t0_ns"] * 1e-9)
        started.set()

    sub = session.declare_subscriber(f"{prefix}/start", on_start)
    try:
        if not started.wait(give_up_s):
            raise RuntimeError("no start")
    finally:
        sub.undeclare()
    return got[0]


def _sleep_until_wall(t_s: float) -> None:
    time.sleep(max(0.0, t_s - time.time()))


def _held(record: Path) -> dict:
    """Whether the run held its rate: ticks the agents skipped, and lateness p99 (ms)."""
    rec = read_recording(record)
    stops = [e["data"] for e in rec.events if e["kind"] == "stop" and e.get("data", {}).get("by", "").startswith("agent/")]
    late = series(rec).lateness_s
    return {"skipped": sum(d.get("skipped", 0) for d in stops), "agent_ticks": sum(d.get("ticks", 0) for d in stops),
            "lateness_ms_p99": float(np.quantile(late, 0.99)) * 1e3 if len(late) else math.nan}


def central_cpu(size: int, short_s: float, long_s: float, folder: Path) -> dict:
    """The central ``run --dry-run --realtime`` (loop and recorder) on the same fleet: its
    process CPU (with its writer process) per tick, a long run less a short one."""
    path, fleet = limited_fleet(size, folder)
    cpu = []
    for seconds in (short_s, long_s):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run([sys.executable, "-m", "fleetctl", "run", "--fleet", str(path), "--dry-run", "--realtime",
                        "--duration", str(seconds), "--record", str(folder / f"central{size}.mcap")],
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False, timeout=300)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
    ticks = (long_s - short_s) * fleet.rate_hz
    return {"cpu_ms_per_tick": (cpu[1] - cpu[0]) / ticks * 1e3, "cores": (cpu[1] - cpu[0]) / (long_s - short_s)}


def limited_fleet(size: int, folder: Path):
    """The benchmark's fleet of ``size`` robots with the article's limits (a real-time run drives it)."""
    data = fleet_of(size)
    data["limits"] = {**data.get("limits", {}), "v_max": 0.5, "w_max": 2.0}
    path = folder / f"bench{size}-limited.yaml"
    path.write_text(yaml.safe_dump(data))
    return path, parse_fleet(path.read_text(), str(path))[0]


def fleet_cost(size: int = 8, quick: bool = False) -> dict:
    """The distributed run's cost beside the central run's at the same N (the ``agents``
    section of ``python -m benchmarks``)."""
    window = 3.0 if quick else 8.0
    with tempfile.TemporaryDirectory() as tmp:
        agents = agents_cpu(size, 1.0, window, 1.0 if quick else 2.0, Path(tmp))
        # twice the window: a difference of two start-ups is noisier than one window
        central = central_cpu(size, 2.0, 2.0 + 2 * window, Path(tmp))
    return {"size": size, "agents": agents, "central": central}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[2, 4, 8, 12])
    ap.add_argument("--duration", type=float, default=10.0, help="law time per size, s")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        print(f"{'agents':>6} {'delay p50':>10} {'delay p99':>10} {'late p99':>9} {'skipped':>8} {'cpu':>6}  holds 100 Hz")
        for size in args.sizes:
            r = run_size(size, args.duration, Path(tmp))
            print(f"{r['agents']:>6} {r['delay_ms_p50']:>8.2f}ms {r['delay_ms_p99']:>8.2f}ms {r['lateness_ms_p99']:>7.2f}ms"
                  f" {r['skipped']:>8} {r['cpu_cores']:>5.2f}c  {'yes' if r['holds'] else 'no'}")


if __name__ == "__main__":
    main()
