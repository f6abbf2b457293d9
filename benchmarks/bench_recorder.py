"""What the MCAP recorder costs the control loop, at N = 8 and N = 100 robots.

    .venv/bin/python benchmarks/bench_recorder.py [--quick] [--json]

1. Cost per tick, on a simulated clock (as fast as the machine runs), with and without
   the recorder, alternated and repeated (medians):
   - loop side: the time ``Recorder.on_tick`` takes on the loop's thread;
   - writer: CPU time of the recorder's thread per tick (serialising and writing);
   - process: CPU time of the whole process per tick, and its increase over the baseline;
   - file: bytes per tick.
2. Real time at 100 Hz (the wall clock, simulated robots, as ``run --dry-run --realtime``),
   with and without the recorder: achieved rate, lateness p50 / p99 / max, and ticks more
   than 2 ms late. A probe first measures how late this host wakes a plain 10 ms sleep,
   since a shared or virtual machine's own stalls show in every run.

The fleets are built here: 4 leaders (a diamond around the main leader, scaled with N)
and N − 4 followers in a ring, each listening to two leaders and the next follower, as in
config/sim8.yaml.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import structlog

from fleetctl.config import Fleet, parse_fleet
from fleetctl.sinks.recorder import Recorder
from fleetctl.session.run import run_fleet


def ring_fleet(n: int, rate_hz: float = 100.0) -> Fleet:
    """N robots: followers R1…R(N−4) in a ring, leaders R(N−3)…RN (RN the main leader)."""
    m = n - 4
    scale = 1.5 * max(1.0, math.sqrt(n / 8))  # room in the hull for the followers
    leaders = [f"R{m + k}" for k in range(1, 5)]
    main = leaders[-1]
    c = [(-0.6, -0.6), (-1.2, 0.0), (-0.6, 0.6)]
    graph: dict = {leaders[k]: {main: [c[k][0] * scale, c[k][1] * scale]} for k in range(3)}
    for i in range(1, m + 1):
        graph[f"R{i}"] = [leaders[(i - 1) % 4], leaders[i % 4], f"R{i % m + 1}"]
    radius = max(2.0, 0.45 * m / (2 * math.pi))  # ≥ 0.45 m between followers at the start
    initial = {
        f"R{i}": {"front": [radius * math.cos(a), radius * math.sin(a)], "theta": a + math.pi}
        for i, a in ((i, 2 * math.pi * (i - 1) / m) for i in range(1, m + 1))
    }
    for k, rid in enumerate(leaders):
        a = k * math.pi / 2
        initial[rid] = {"front": [0.5 * scale * math.cos(a) - 0.5, 0.5 * scale * math.sin(a)], "theta": 0.0}
    robots = [{"id": f"R{i}", "role": "follower"} for i in range(1, m + 1)]
    robots += [{"id": rid, "role": "leader"} for rid in leaders[:3]] + [{"id": main, "role": "main_leader"}]
    data = {
        "version": 1, "name": f"ring{n}", "rate_hz": rate_hz, "duration_s": 72, "limits": {"l": 0.15},
        "robots": robots, "graph": graph,
        "trajectory": {"kind": "lemniscate", "center": [0, 0], "a": 2.0, "b": 2.0, "period": 72},
        "formation": {"rotation": "trajectory_heading", "scaling": {"kind": "cosine", "amplitude": 0.25, "period": 72}},
        "gains": {"k_m": 1.0, "k_f": 2.0, "k_c": 3.0},
        "avoidance": {"d": 0.2, "epsilon": 0.5, "w": 0.1, "rho_max": 50},
        "sim": {"initial": initial},
    }
    return parse_fleet(json.dumps(data), f"<ring{n}>")[0]


class _Probe:
    """Sink measuring the run from its first tick to its stop: process CPU, wall, tick starts."""

    def __init__(self) -> None:
        self.now_ns: list[int] = []
        self.late_ms: list[float] = []

    def on_tick(self, rec) -> None:
        if not self.now_ns:
            self.cpu0, self.wall0 = time.process_time(), time.perf_counter()
        self.now_ns.append(rec.now_ns)
        self.late_ms.append(rec.lateness_s * 1e3)

    def on_stop(self, reason: str) -> None:
        self.cpu_s, self.wall_s = time.process_time() - self.cpu0, time.perf_counter() - self.wall0


class _Timed:
    """Forwards to a Recorder and times its ``on_tick`` on the loop's thread."""

    def __init__(self, recorder: Recorder) -> None:
        self.recorder, self.on_tick_ns = recorder, 0

    def on_start(self, info) -> None:
        self.recorder.on_start(info)

    def on_tick(self, rec) -> None:
        t = time.perf_counter_ns()
        self.recorder.on_tick(rec)
        self.on_tick_ns += time.perf_counter_ns() - t

    def on_event(self, event) -> None:
        self.recorder.on_event(event)

    def on_stop(self, reason: str) -> None:
        self.recorder.on_stop(reason)


def _run(fleet: Fleet, duration_s: float, record: Path | None, realtime: bool) -> dict:
    probe = _Probe()
    timed = _Timed(Recorder(record)) if record else None
    sinks = [timed, probe] if timed else [probe]  # the probe stops last: after the writer's join
    result = run_fleet(fleet, dry_run=True, realtime=realtime, duration_s=duration_s, sinks=sinks)
    ticks = result.ticks
    out = {"ticks": ticks, "cpu_us": probe.cpu_s / ticks * 1e6, "wall_us": probe.wall_s / ticks * 1e6}
    span_s = (probe.now_ns[-1] - probe.now_ns[0]) * 1e-9
    late = np.array(probe.late_ms)
    out |= {"rate_hz": (ticks - 1) / span_s, "late_p50_ms": float(np.percentile(late, 50)),
            "late_p90_ms": float(np.percentile(late, 90)),
            "late_p99_ms": float(np.percentile(late, 99)), "late_max_ms": float(late.max()),
            "late_over_2ms": int(np.sum(late > 2.0))}
    if timed:
        stats = timed.recorder.stats
        out |= {"on_tick_us": timed.on_tick_ns / ticks * 1e-3, "writer_us": stats.writer_cpu_s / ticks * 1e6,
                "dropped": stats.dropped, "bytes_per_tick": record.stat().st_size / ticks}
    return out


def _median(runs: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in runs)


def cost(n: int, duration_s: float, repeats: int, folder: Path) -> dict:
    """Per-tick cost of recording, on a simulated clock, alternating with the baseline."""
    fleet = ring_fleet(n)
    base, rec = [], []
    for k in range(repeats):
        base.append(_run(fleet, duration_s, None, realtime=False))
        rec.append(_run(fleet, duration_s, folder / f"cost{n}-{k}.mcap", realtime=False))
    return {
        "n": n, "ticks": rec[0]["ticks"],
        "base_cpu_us": _median(base, "cpu_us"), "rec_cpu_us": _median(rec, "cpu_us"),
        "base_wall_us": _median(base, "wall_us"), "rec_wall_us": _median(rec, "wall_us"),
        "on_tick_us": _median(rec, "on_tick_us"), "writer_us": _median(rec, "writer_us"),
        "bytes_per_tick": _median(rec, "bytes_per_tick"), "dropped": max(r["dropped"] for r in rec),
    }


def realtime(n: int, duration_s: float, repeats: int, folder: Path) -> dict:
    """The loop at 100 Hz on the wall clock, with and without recording (alternated)."""
    fleet = ring_fleet(n)
    runs: dict[str, list[dict]] = {"off": [], "on": []}
    for k in range(repeats):
        runs["off"].append(_run(fleet, duration_s, None, realtime=True))
        runs["on"].append(_run(fleet, duration_s, folder / f"rt{n}-{k}.mcap", realtime=True))
    keys = ("rate_hz", "late_p50_ms", "late_p90_ms", "late_p99_ms", "late_max_ms", "late_over_2ms")
    out = {"n": n, "ticks": runs["on"][0]["ticks"]}
    for mode, rs in runs.items():
        out[mode] = {key: _median(rs, key) for key in keys}
    out["on"]["dropped"] = max(r["dropped"] for r in runs["on"])
    return out


def sleep_probe(seconds: float = 5.0, period_s: float = 0.01) -> dict:
    """How late this host wakes a thread from a plain ``period_s`` wait (ms)."""
    wake = threading.Event()
    late = []
    for _ in range(int(seconds / period_s)):
        t = time.perf_counter()
        wake.wait(period_s)
        late.append((time.perf_counter() - t - period_s) * 1e3)
    a = np.array(late)
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def _print(costs: list[dict], rts: list[dict], probe: dict) -> None:
    print("recorder cost per tick (simulated clock, medians; with the recorder the wall time per tick is")
    print("the writer's when it is the slower: a simulated clock waits for it rather than drop)")
    print(f"  {'N':>4} {'ticks':>6} {'loop on_tick':>13} {'writer CPU':>11} {'process CPU base→rec':>22} "
          f"{'wall base→rec':>17} {'bytes':>7} {'dropped':>8}")
    for c in costs:
        print(f"  {c['n']:>4} {c['ticks']:>6} {c['on_tick_us']:>10.1f} µs {c['writer_us']:>8.0f} µs "
              f"{c['base_cpu_us']:>8.0f} → {c['rec_cpu_us']:>6.0f} µs (+{c['rec_cpu_us'] - c['base_cpu_us']:.0f})"
              f" {c['base_wall_us']:>6.0f} → {c['rec_wall_us']:>5.0f} µs {c['bytes_per_tick']:>7.0f} {c['dropped']:>8}")
    print(f"\nhost wake-up lateness of a plain 10 ms wait: p50 {probe['p50_ms']:.3f}, p99 {probe['p99_ms']:.3f}, "
          f"max {probe['max_ms']:.1f} ms")
    print("real time at 100 Hz (medians)")
    print(f"  {'N':>4} {'record':>6} {'rate':>9} {'lateness p50':>13} {'p90':>9} {'p99':>9} {'max':>9} {'>2 ms':>6}")
    for r in rts:
        for mode in ("off", "on"):
            m = r[mode]
            print(f"  {r['n']:>4} {mode:>6} {m['rate_hz']:>6.2f} Hz {m['late_p50_ms']:>10.3f} ms "
                  f"{m['late_p90_ms']:>6.2f} ms {m['late_p99_ms']:>6.2f} ms {m['late_max_ms']:>6.1f} ms "
                  f"{m['late_over_2ms']:>6.0f}")
        print(f"  {'':>4} {'':>6} recorder dropped {r['on']['dropped']} of {r['ticks']} ticks")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs (about 30 s in all)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    repeats, sim_s, rt_s = (1, 5.0, 4.0) if args.quick else (3, 10.0, 10.0)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        costs = [cost(8, 2 * sim_s, repeats, folder), cost(100, sim_s, repeats, folder)]
        probe = sleep_probe()
        rts = [realtime(8, rt_s, max(1, repeats - 1), folder), realtime(100, rt_s, max(1, repeats - 1), folder)]
    if args.json:
        print(json.dumps({"cost": costs, "realtime": rts, "host_sleep": probe}, indent=2))
    else:
        _print(costs, rts, probe)


if __name__ == "__main__":
    main()
