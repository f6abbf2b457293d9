"""What recording costs the control loop: the recorder on the Foxglove SDK against the
former all-JSON writer and against no recording, in the same run.

    .venv/bin/python benchmarks/bench_recorder.py [--quick] [--json] [--pairs K]

1. Cost per tick on a simulated clock (as fast as the machine runs), N = 8 and N = 100,
   four ways alternated and repeated (medians): no recording; the former writer (every
   channel JSON through ``json.dumps`` of dicts, the ``mcap`` library's writer); the
   recorder's thread form and the recorder (its child process), both on the Foxglove SDK's
   MCAP writer with zstd level 1, the per-tick channels protobuf and the transforms and
   scene Foxglove's protobuf, all from fixed layouts, each run of ticks encoded at once
   (one numpy scatter per channel), the rarer fleetctl channels JSON by orjson. Figures:
   the writer's CPU per tick (its thread's, or its process's), the loop's own time in
   ``on_tick``, the whole process's CPU per tick, bytes per tick.
2. Real time (the wall clock, simulated robots, as ``run --dry-run --realtime``): N = 8 at
   500 Hz and N = 100 at 100 Hz, the same three ways: lateness p50 / p99 / max and ticks
   dropped. A probe first measures how late this host wakes a plain wait, since a shared
   or virtual machine's own stalls show in every run.

3. ``--pairs K``: only the lateness, K alternated pairs of runs without and with the
   recorder: the median of the pairs' differences, since this host's own lateness drifts
   between runs by more than the target.

Targets: writer CPU ≤ 100 µs a tick at N = 8 and ≤ 1 ms at N = 100; lateness p99 with
recording within 0.1 ms of recording off.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import structlog
from mcap.writer import CompressionType, Writer

from fleetctl.config.scenarios import ring_fleet
from fleetctl.control.geometry import hull_outline
from fleetctl.session.run import run_fleet
from fleetctl.records import RunInfo, TickRecord
from fleetctl.sinks.channels import (
    JSON_CHANNELS,
    POSES_TOPIC,
    STATE_TOPIC,
    TIMING_TOPIC,
    pose_frame_message,
    status_message,
)
from fleetctl.sinks.recorder import Recorder, ThreadRecorder
from fleetctl.sinks.state import FLEET_STATE_SCHEMA, fleet_state, json_value
from fleetctl.sinks.worker import QueuedSink, Work

# ------------------------------------------------------------------ the former writer
#
# The baseline: what the recorder did before it moved to the SDK, kept here in brief —
# the same channels and rates, every message a dict through json.dumps, the visual ones
# with the hand-written Foxglove JSON layout, written by the mcap library.


def _stamp(t_ns: int) -> dict:
    sec, nsec = divmod(max(0, int(t_ns)), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _pose(xy, zw=(0.0, 1.0)) -> dict:
    return {"position": {"x": xy[0], "y": xy[1], "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": zw[0], "w": zw[1]}}


def _yaws(theta) -> list:
    half = 0.5 * np.asarray(theta, dtype=float)
    return np.round(np.stack([np.sin(half), np.cos(half)], axis=-1), 6).tolist()


def _entity(t_ns: int, eid: str, **primitives) -> dict:
    out = {"timestamp": _stamp(t_ns), "frame_id": "world", "id": eid, "lifetime": {"sec": 0, "nsec": 0},
           "frame_locked": False, "metadata": []}
    for name in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        out[name] = primitives.pop(name, [])
    return out


def _former_visual(t_ns: int, info: RunInfo, rec: TickRecord) -> list[tuple[str, dict]]:
    stamp, planar = _stamp(t_ns), np.round(rec.pose[:, :2], 4).tolist()
    tf = {"transforms": [{"timestamp": stamp, "parent_frame_id": "world", "child_frame_id": rid,
                          "translation": {"x": xy[0], "y": xy[1], "z": 0.0},
                          "rotation": {"x": 0.0, "y": 0.0, "z": zw[0], "w": zw[1]}}
                         for rid, xy, zw in zip(info.ids, planar, _yaws(rec.pose[:, 2]))]}
    front = {"timestamp": stamp, "frame_id": "world",
             "poses": [_pose(xy, zw) for xy, zw in zip(np.round(rec.front, 4).tolist(), _yaws(rec.pose[:, 2]))]}
    leaders = [k for k, r in enumerate(info.roles) if r != "follower"]
    hull, polygon = hull_outline(rec.front[leaders])
    color = {"r": 0.9, "g": 0.5, "b": 0.1, "a": 1.0}
    line = {"type": 1 if polygon else 0, "pose": _pose((0.0, 0.0)), "thickness": 0.02, "scale_invariant": False,
            "points": [{"x": x, "y": y, "z": 0.0} for x, y in np.round(hull, 4).tolist()], "color": color,
            "colors": [], "indices": []}
    size = {"x": 0.05, "y": 0.05, "z": 0.05}
    targets = [{"pose": _pose(xy), "size": size, "color": color} for xy in np.round(rec.target, 4).tolist()]
    scene = {"deletions": [], "entities": [_entity(t_ns, "leaders_hull", lines=[line]),
                                           _entity(t_ns, "targets", spheres=targets)]}
    return [("/fleet/tf", tf), ("/fleet/front_points", front), ("/fleet/scene", scene)]


#: The former writer's JSON channels and their schemas (the per-tick ones were JSON too).
FORMER_JSON = {STATE_TOPIC: FLEET_STATE_SCHEMA, POSES_TOPIC: {}, TIMING_TOPIC: {}} | {
    t: schema for t, (_, schema) in JSON_CHANNELS.items()}


class _FormerWork(Work):
    def __init__(self, path: Path, info: RunInfo):
        self.info, self.idle_s = info, 0.25
        self.file = path.open("wb")
        self.writer = Writer(self.file, chunk_size=512 * 1024, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="former")
        self.channels = {}
        for topic in (*FORMER_JSON, "/fleet/tf", "/fleet/front_points", "/fleet/scene"):
            schema = FORMER_JSON.get(topic, {})
            sid = self.writer.register_schema(name=topic, encoding="jsonschema", data=json.dumps(schema).encode())
            self.channels[topic] = self.writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self.encode = json.JSONEncoder(separators=(",", ":"), default=json_value).encode

    def _add(self, topic: str, t_ns: int, message: dict) -> None:
        self.writer.add_message(self.channels[topic], t_ns, self.encode(message).encode(), t_ns)

    def tick(self, rec: TickRecord, visual: bool = True) -> None:
        t = rec.t_ns
        self._add("/fleet/state", t, fleet_state(rec, self.info))
        if rec.frame is not None:
            self._add("/fleet/poses", t, pose_frame_message(rec.tick, rec.frame))
        self._add("/fleet/timing", t, {"tick": rec.tick, "t_ns": rec.t_ns, "now_ns": rec.now_ns,
                                       "lateness_s": rec.lateness_s, "compute_s": rec.compute_s, "dropped": 0,
                                       "send_failed": list(rec.send_failed)})
        if rec.tick % 10 == 0:
            self._add("/fleet/status", t, status_message(rec))
        if visual and rec.tick % 5 == 0:
            for topic, message in _former_visual(t, self.info, rec):
                self._add(topic, t, message)

    def ticks(self, batch, visual, status) -> None:
        for i, view in enumerate(np.broadcast_to(visual, batch.k)):
            self.tick(batch.record(i), bool(view))

    def idle(self) -> None:
        self.writer.flush()

    def finish(self, reason: str, cpu_s: float) -> None:
        self.writer.finish()
        self.file.close()


class FormerRecorder(QueuedSink):
    thread_name = "former-recorder"

    def __init__(self, path: Path):
        super().__init__()
        self.path = path

    def _open(self, info: RunInfo) -> Work:
        return _FormerWork(self.path, info)


# ------------------------------------------------------------------ measuring

WRITERS = {"off": None, "former": FormerRecorder, "thread": ThreadRecorder, "child": Recorder}


class _Probe:
    """Sink measuring the run from its first tick to its stop: process CPU, wall, lateness."""

    path = None

    def __init__(self) -> None:
        self.late_ms: list[float] = []

    def on_start(self, info) -> None:
        pass

    def on_event(self, event) -> None:
        pass

    def on_tick(self, rec) -> None:
        if not self.late_ms:
            self.cpu0, self.wall0 = time.process_time(), time.perf_counter()
        self.late_ms.append(rec.lateness_s * 1e3)

    def on_stop(self, ending) -> None:
        self.cpu_s, self.wall_s = time.process_time() - self.cpu0, time.perf_counter() - self.wall0


class _Timed:
    """Forwards to a writer sink and times its ``on_tick`` on the loop's thread."""

    path = None

    def __init__(self, sink) -> None:
        self.sink, self.on_tick_ns = sink, 0

    def on_start(self, info) -> None:
        self.sink.on_start(info)

    def on_tick(self, rec) -> None:
        t = time.perf_counter_ns()
        self.sink.on_tick(rec)
        self.on_tick_ns += time.perf_counter_ns() - t

    def on_event(self, event) -> None:
        self.sink.on_event(event)

    def on_stop(self, ending) -> None:
        self.sink.on_stop(ending)


def _run(n: int, rate_hz: float, duration_s: float, writer: str, folder: Path, realtime: bool) -> dict:
    fleet = ring_fleet(n, rate_hz=rate_hz)
    probe = _Probe()
    path = folder / f"{writer}-{n}-{rate_hz:g}-{time.monotonic_ns()}.mcap"
    timed = _Timed(WRITERS[writer](path)) if WRITERS[writer] else None
    sinks = [timed, probe] if timed else [probe]  # the probe stops last: after the writer's join
    result = run_fleet(fleet, dry_run=True, realtime=realtime, duration_s=duration_s, sinks=sinks, force=True,
                       handle_signals=False)
    ticks = result.ticks
    late = np.array(probe.late_ms)
    out = {"ticks": ticks, "cpu_us": probe.cpu_s / ticks * 1e6, "late_p50_ms": float(np.percentile(late, 50)),
           "late_p99_ms": float(np.percentile(late, 99)), "late_max_ms": float(late.max())}
    if timed:
        stats = timed.sink.stats
        out |= {"on_tick_us": timed.on_tick_ns / ticks * 1e-3, "writer_us": stats.writer_cpu_s / ticks * 1e6,
                "dropped": stats.dropped, "bytes_per_tick": path.stat().st_size / ticks}
        path.unlink()
    return out


def _median(runs: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in runs if key in r)


def compare(n: int, rate_hz: float, duration_s: float, repeats: int, folder: Path, realtime: bool) -> dict:
    """The three ways, alternated ``repeats`` times; medians of each figure."""
    runs: dict[str, list[dict]] = {w: [] for w in WRITERS}
    for _ in range(repeats):
        for w in WRITERS:
            runs[w].append(_run(n, rate_hz, duration_s, w, folder, realtime))
    keys = ("cpu_us", "late_p50_ms", "late_p99_ms", "late_max_ms", "on_tick_us", "writer_us", "bytes_per_tick",
            "dropped")
    return {"n": n, "rate_hz": rate_hz, "ticks": runs["off"][0]["ticks"], "realtime": realtime,
            **{w: {k: _median(rs, k) for k in keys if k in rs[0]} for w, rs in runs.items()}}


def sleep_probe(seconds: float = 3.0, period_s: float = 0.002) -> dict:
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
    print("cost per tick, simulated clock (medians); writer = the writer thread's CPU, loop = on_tick on the loop")
    print(f"  {'N':>4} {'writer':>7} {'writer CPU':>11} {'loop':>8} {'process CPU':>12} {'bytes':>7}")
    for c in costs:
        for w in WRITERS:
            m = c[w]
            extra = (f"{m['writer_us']:>8.0f} µs {m['on_tick_us']:>5.1f} µs" if w != "off" else f"{'':>11} {'':>8}")
            size = f"{m['bytes_per_tick']:>7.0f}" if w != "off" else ""
            print(f"  {c['n']:>4} {w:>7} {extra} {m['cpu_us']:>9.0f} µs {size}")
    print(f"\nhost wake-up lateness of a plain 2 ms wait: p50 {probe['p50_ms']:.3f}, p99 {probe['p99_ms']:.3f}, "
          f"max {probe['max_ms']:.1f} ms")
    print("real time (medians); writer CPU includes each wake's cold start (the child wakes every 0.25 s)")
    print(f"  {'N':>4} {'rate':>7} {'writer':>7} {'lateness p50':>13} {'p99':>9} {'max':>9} {'p99 − off':>10} "
          f"{'dropped':>8} {'writer CPU':>11}")
    for r in rts:
        off = r["off"]["late_p99_ms"]
        for w in WRITERS:
            m = r[w]
            cpu = f"{m['writer_us']:>8.0f} µs" if "writer_us" in m else ""
            print(f"  {r['n']:>4} {r['rate_hz']:>4.0f} Hz {w:>7} {m['late_p50_ms']:>10.3f} ms {m['late_p99_ms']:>6.3f} ms "
                  f"{m['late_max_ms']:>6.2f} ms {m['late_p99_ms'] - off:>+7.3f} ms {m.get('dropped', 0):>8.0f} {cpu}")


def lateness_pairs(n: int, rate_hz: float, pairs: int, duration_s: float, folder: Path) -> dict:
    """``pairs`` real-time runs without and with the recorder, alternated: each pair's
    difference of lateness p99 (ms), so that the host's drift between runs cancels."""
    diffs, offs = [], []
    for _ in range(pairs):
        off = _run(n, rate_hz, duration_s, "off", folder, True)["late_p99_ms"]
        on = _run(n, rate_hz, duration_s, "child", folder, True)["late_p99_ms"]
        diffs.append(on - off)
        offs.append(off)
    q1, median, q3 = np.percentile(diffs, [25, 50, 75])
    return {"n": n, "rate_hz": rate_hz, "pairs": pairs, "diff_ms": diffs, "off_ms": offs,
            "median_ms": float(median), "q1_ms": float(q1), "q3_ms": float(q3)}


def _print_pairs(results: list[dict]) -> None:
    print("lateness p99, recorder on − off, paired runs (median and quartiles of the pairs)")
    for r in results:
        print(f"  N = {r['n']:>3} at {r['rate_hz']:>3.0f} Hz, {r['pairs']} pairs: {r['median_ms']:+.3f} ms "
              f"(quartiles {r['q1_ms']:+.3f} to {r['q3_ms']:+.3f}); off alone p99 "
              f"{min(r['off_ms']):.2f} to {max(r['off_ms']):.2f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs, one repeat")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--pairs", type=int, metavar="K",
                        help="only the lateness: K alternated pairs of 10 s runs, off and on, for each case")
    args = parser.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    if args.pairs:
        with tempfile.TemporaryDirectory() as tmp:
            results = [lateness_pairs(8, 500.0, args.pairs, 10.0, Path(tmp)),
                       lateness_pairs(100, 100.0, args.pairs, 10.0, Path(tmp))]
        if args.json:
            print(json.dumps(results, indent=2))
        else:
            _print_pairs(results)
        return
    repeats, sim_s, rt_s = (1, 5.0, 5.0) if args.quick else (3, 10.0, 10.0)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        costs = [compare(8, 100.0, 2 * sim_s, repeats, folder, realtime=False),
                 compare(100, 100.0, sim_s, repeats, folder, realtime=False)]
        probe = sleep_probe()
        rts = [compare(8, 500.0, rt_s, repeats, folder, realtime=True),
               compare(100, 100.0, rt_s, repeats, folder, realtime=True)]
    if args.json:
        print(json.dumps({"cost": costs, "realtime": rts, "host_sleep": probe}, indent=2))
    else:
        _print(costs, rts, probe)


if __name__ == "__main__":
    main()
