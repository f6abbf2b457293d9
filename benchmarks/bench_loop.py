"""Loop benchmark: cost per tick against fleet size, and rate/jitter on the wall clock.

    .venv/bin/python benchmarks/bench_loop.py [--seconds 3] [--cost-only]

(The fuller table, with baselines, is ``python -m benchmarks``.)

1. Cost per tick (law, (v, w) mapping, simulated links and pose source) for N robots, on a
   simulated clock, against the N = 8 baseline measured in the same run.
2. Pacing at 100 Hz on the monotonic clock for N = 8 and N = 100: achieved rate and lateness
   percentiles, against a baseline loop that sleeps one period per tick (what the loop does
   not do), measured in the same run.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time

import numpy as np
import structlog

from fleetctl.config.scenarios import ring_fleet
from fleetctl.reasons import End, Ending
from fleetctl.clock import MonotonicClock, SimClock
from fleetctl.session.loop import ControlLoop
from fleetctl.session.run import open_adapters
from fleetctl.sinks.base import Sink


class _Timing(Sink):
    def __init__(self):
        self.compute, self.late, self.t_ns = [], [], []

    def on_tick(self, rec):
        self.compute.append(rec.compute_s)
        self.late.append(rec.lateness_s)
        self.t_ns.append(rec.now_ns)


def _loop(n: int, clock):
    fleet = ring_fleet(n)
    source, links, _, _ = open_adapters(fleet, clock, dry_run=True)
    source.start()
    for link in links.values():
        link.connect()
    timing = _Timing()
    return ControlLoop(fleet, source, links, clock, [timing]), timing, source


def cost_per_tick(n: int, seconds: float) -> float:
    loop, timing, source = _loop(n, SimClock())
    loop.run(seconds)
    source.close()
    return statistics.median(timing.compute) * 1e6


def paced(n: int, seconds: float) -> dict:
    loop, timing, source = _loop(n, MonotonicClock())
    loop.run(seconds)
    source.close()
    late = np.array(timing.late) * 1e3
    span = (timing.t_ns[-1] - timing.t_ns[0]) * 1e-9
    return {"rate": (len(timing.t_ns) - 1) / span, "p50": np.percentile(late, 50), "p99": np.percentile(late, 99),
            "max": late.max()}


def sleep_period_baseline(n: int, seconds: float) -> dict:
    """The naive loop: work, then time.sleep(period). Its rate drifts below 100 Hz."""
    loop, timing, source = _loop(n, SimClock())
    period, ticks, starts = 0.01, round(seconds * 100), []
    for _ in range(ticks):
        starts.append(time.monotonic())
        loop.step(loop.clock.now_ns())
        loop.clock.advance(loop.period_ns)
        time.sleep(period)
    loop.stop_all(Ending(End.DURATION))
    source.close()
    late = (np.array(starts) - starts[0] - np.arange(ticks) * period) * 1e3
    return {"rate": (ticks - 1) / (starts[-1] - starts[0]), "p50": np.percentile(late, 50),
            "p99": np.percentile(late, 99), "max": late.max()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="wall-clock seconds per paced run")
    parser.add_argument("--cost-only", action="store_true", help="only the cost per tick (part 1)")
    args = parser.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))

    print("cost per tick (median compute time, simulated clock, 10 s of ticks)")
    base = cost_per_tick(8, 10.0)
    print(f"  N =   8: {base:8.1f} µs/tick   (baseline)")
    for n in (25, 50, 100, 200):
        cost = cost_per_tick(n, 10.0)
        print(f"  N = {n:3d}: {cost:8.1f} µs/tick   {cost / base:5.2f}× the baseline for {n / 8:5.1f}× the robots")
    if args.cost_only:
        return

    print(f"\npacing at 100 Hz on the monotonic clock ({args.seconds:g} s each)")
    for n in (8, 100):
        ours = paced(n, args.seconds)
        naive = sleep_period_baseline(n, args.seconds)
        for label, r in (("deadline loop     ", ours), ("sleep(period) base", naive)):
            print(f"  N = {n:3d} {label}: {r['rate']:7.2f} Hz, lateness p50 {r['p50']:7.3f} ms,"
                  f" p99 {r['p99']:7.3f} ms, max {r['max']:7.3f} ms")


if __name__ == "__main__":
    main()
