"""Agents on loopback: agent-to-agent delay, and how many agents at 100 Hz this machine holds.

    .venv/bin/python -m benchmarks.bench_agents                # sim8, then 2..12 agents
    .venv/bin/python -m benchmarks.bench_agents --sizes 4 8 --duration 10

Each size runs ``run --dry-run --agents`` (world, agents, recorder as processes around one
Zenoh router). Delay: a neighbour's broadcast from its publication to its arrival (both
stamped on this host's wall clock), as every agent measured it. An agent "holds" 100 Hz
when it skipped no tick and its lateness stayed below a period at the 99th percentile.
Larger fleets than sim8 add followers listening to the three secondary leaders.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from fleetctl.agents.launch import run_agents
from fleetctl.sinks.reading import read_recording
from fleetctl.audit.recording import series
from fleetctl.config import parse_fleet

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
