"""Memory the verdict's metrics keep per tick: about zero after warm-up.

    .venv/bin/python benchmarks/bench_memory.py [--ticks 100000] [--loop]

1. The ``Metrics`` sink alone, fed 10⁵ ticks of config/sim8.yaml's shape (8 robots, a
   tick record like the loop's, fresh arrays every tick): tracemalloc's retained bytes
   after 10⁴ ticks (warm-up) and after the last, and their difference per tick.
2. With ``--loop``: a whole dry run of config/lab4.yaml (4 robots, simulated clock, no
   recording) for the same number of ticks, the loop and every sink included.

The baseline is the earlier design, which kept a dict of per-tick figures: about 850 bytes
a tick at N = 8 (85 MB for a 15-minute run at 100 Hz).
"""

from __future__ import annotations

import argparse
import gc
import tracemalloc
from pathlib import Path

import numpy as np

from fleetctl.config import load_fleet
from fleetctl.control.geometry import pairwise_distances
from fleetctl.records import RunInfo, TickRecord
from fleetctl.sinks.base import Sink
from fleetctl.sinks.verdict import Metrics

ROOT = Path(__file__).resolve().parents[1]
WARMUP = 10_000


def _tick(k: int, n: int, rng: np.random.Generator) -> TickRecord:
    t = k * 0.01
    front = rng.normal(size=(n, 2))
    target = front + rng.normal(scale=1e-3, size=(n, 2))
    return TickRecord(
        tick=k, t=t, t_ns=int(t * 1e9), ref_p=np.zeros(2), ref_v=np.zeros(2), pose=rng.normal(size=(n, 3)),
        pose_valid=np.ones(n, bool), pose_age_s=np.zeros(n), front=front, distances=pairwise_distances(front),
        target=target, nominal=rng.normal(scale=0.1, size=(n, 2)), repulsive=np.zeros((n, 2)),
        u=rng.normal(size=(n, 2)), v=rng.normal(size=n), w=rng.normal(size=n),
        saturated=rng.random(n) < 0.1, stopped=np.zeros(n, bool),
        lateness_s=abs(rng.normal(scale=1e-4)), compute_s=abs(rng.normal(5e-4, 1e-4)),
    )


def metrics_alone(ticks: int) -> tuple[int, int]:
    fleet = load_fleet(ROOT / "config" / "sim8.yaml")
    metrics = Metrics(bounds=fleet.plan().bounds)
    metrics.on_start(RunInfo.of(fleet, "", ("sim", "sim"), True, 0))
    rng = np.random.default_rng(0)
    n = len(fleet.robots)
    tracemalloc.start()
    for k in range(ticks):
        metrics.on_tick(_tick(k, n, rng))
        if k + 1 == WARMUP:
            gc.collect()
            warm = tracemalloc.get_traced_memory()[0]
    gc.collect()
    end = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    metrics.verdict()  # still computes from what it kept
    return warm, end


class _Mark(Sink):
    """Reads tracemalloc after the warm-up tick."""

    def __init__(self):
        self.warm = None

    def on_tick(self, record: TickRecord) -> None:
        if record.tick + 1 == WARMUP:
            gc.collect()
            self.warm = tracemalloc.get_traced_memory()[0]


def whole_loop(ticks: int) -> tuple[int, int]:
    from fleetctl.session.run import run_fleet

    fleet = load_fleet(ROOT / "config" / "lab4.yaml")
    fleet = fleet.model_copy(update={"pose_source": fleet.pose_source.model_copy(update={"kind": "sim"})})
    mark = _Mark()
    tracemalloc.start()
    run_fleet(fleet, dry_run=True, duration_s=(ticks - 1) / fleet.rate_hz, sinks=[mark], handle_signals=False)
    gc.collect()
    end = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    return mark.warm, end


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=100_000)
    parser.add_argument("--loop", action="store_true", help="also measure a whole dry run")
    args = parser.parse_args()
    runs = [("Metrics sink, N = 8", metrics_alone)] + ([("dry run of lab4, whole loop", whole_loop)] if args.loop else [])
    for name, fn in runs:
        warm, end = fn(args.ticks)
        per_tick = (end - warm) / (args.ticks - WARMUP)
        print(f"{name}: {warm / 1e3:.1f} KB after {WARMUP} ticks, {end / 1e3:.1f} KB after {args.ticks}: "
              f"{per_tick:.2f} bytes retained per tick (earlier design: ~850)")


if __name__ == "__main__":
    main()
