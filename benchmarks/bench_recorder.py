"""What recording costs the control loop and its writer process, with baselines measured in
the same run.

    .venv/bin/python benchmarks/bench_recorder.py [--quick] [--json]

1. Cost per tick on a simulated clock (as fast as the machine runs), N = 8 and N = 100,
   alternated and repeated (medians of 3): no recording (the baseline); the recorder; the
   recorder with a live view and a Foxglove WebSocket client subscribed to every channel.
   Figures: the writer process's CPU per tick, the loop's own time in ``on_tick``, the run's
   process CPU per tick (loop and sender thread; the writer is another process), bytes per tick.
2. Real time (the wall clock, as ``run --dry-run --realtime``): N = 8 at 500 Hz and N = 100
   at 100 Hz, the same three ways: lateness p50 / p99, ticks dropped, the same CPU figures.
   With a viewer connected the run's process costs what it costs without one: it does
   no encoding (the writer process encodes once, for the file and the viewer together).
3. The encoders, on one batch of 25 ticks of a real run (µs per message, medians of 3):
   the templates the writer uses against building each message with the protobuf runtime
   (``fleetctl.FleetState``) and with the Foxglove SDK's typed messages
   (``foxglove.FrameTransforms``), from which the templates are made.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import structlog
import websockets

from fleetctl.config.scenarios import ring_fleet
from fleetctl.session.run import run_fleet
from fleetctl.sinks.base import Sink
from fleetctl.sinks.recorder import Recorder

WAYS = ("off", "recorder", "live+viewer")


class _Probe(Sink):
    """Measures the run from its first tick to its stop: the process's CPU, lateness (and
    with ``keep`` its records)."""

    def __init__(self, keep: bool = False) -> None:
        self.late_ms: list[float] = []
        self.records: list | None = [] if keep else None

    def on_start(self, info) -> None:
        self.info = info

    def on_tick(self, rec) -> None:
        if not self.late_ms:
            self.cpu0 = time.process_time()
        self.late_ms.append(rec.lateness_s * 1e3)
        if self.records is not None:
            self.records.append(rec)

    def on_stop(self, ending) -> None:
        self.cpu_s = time.process_time() - self.cpu0


class _Timed(Sink):
    """Forwards to the recorder and times its ``on_tick`` on the loop's thread."""

    needs_distances = False

    def __init__(self, sink: Recorder) -> None:
        self.sink, self.on_tick_ns, self.path = sink, 0, sink.path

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


class _Viewer(Sink):
    """A Foxglove WebSocket client subscribed to every channel before the first tick."""

    def __init__(self, recorder: Recorder) -> None:
        self.recorder, self.messages, self.subscribed, self.done = recorder, 0, threading.Event(), threading.Event()

    def on_start(self, info) -> None:
        self.thread = threading.Thread(target=asyncio.run, args=(self._watch(),), daemon=True)
        self.thread.start()
        if not self.subscribed.wait(30.0):
            raise RuntimeError("the viewer did not subscribe in 30 s")

    async def _watch(self) -> None:
        url = f"ws://127.0.0.1:{self.recorder.port}"
        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
            channels: dict = {}
            while len(channels) < 12:
                msg = json.loads(await ws.recv())
                if msg["op"] == "advertise":
                    channels |= {c["id"]: c for c in msg["channels"]}
            await ws.send(json.dumps({"op": "subscribe",
                                      "subscriptions": [{"id": k, "channelId": c} for k, c in enumerate(channels)]}))
            self.subscribed.set()
            while not self.done.is_set():
                try:
                    frame = await asyncio.wait_for(ws.recv(), timeout=0.5)
                except TimeoutError:
                    continue
                except websockets.ConnectionClosed:  # the run ended first
                    return
                self.messages += isinstance(frame, bytes) and frame[0] == 0x01

    def on_stop(self, ending) -> None:
        self.done.set()
        self.thread.join(10.0)


def _run(n: int, rate_hz: float, duration_s: float, way: str, folder: Path, realtime: bool) -> dict:
    probe, path = _Probe(), folder / f"{way}-{n}-{time.monotonic_ns()}.mcap"
    sinks: list = [probe]
    if way != "off":
        recorder = Recorder(path, live=("127.0.0.1", 0) if way == "live+viewer" else None)
        timed = _Timed(recorder)
        sinks = [timed, *([_Viewer(recorder)] if way == "live+viewer" else []), probe]  # the probe stops last
    result = run_fleet(ring_fleet(n, rate_hz=rate_hz), dry_run=True, realtime=realtime, duration_s=duration_s,
                       sinks=sinks, force=True, handle_signals=False)
    ticks, late = result.ticks, np.array(probe.late_ms)
    out = {"ticks": ticks, "cpu_us": probe.cpu_s / ticks * 1e6, "late_p50_ms": float(np.percentile(late, 50)),
           "late_p99_ms": float(np.percentile(late, 99))}
    if way != "off":
        out |= {"on_tick_us": timed.on_tick_ns / ticks * 1e-3, "writer_us": recorder.writer_cpu_s / ticks * 1e6,
                "dropped": recorder.dropped, "bytes_per_tick": path.stat().st_size / ticks}
        if way == "live+viewer":
            out["viewer_messages"] = sinks[1].messages
        path.unlink()
    return out


def compare(n: int, rate_hz: float, duration_s: float, repeats: int, folder: Path, realtime: bool) -> dict:
    """The three ways, alternated ``repeats`` times; medians of each figure."""
    runs: dict[str, list[dict]] = {w: [] for w in WAYS}
    for _ in range(repeats):
        for w in WAYS:
            runs[w].append(_run(n, rate_hz, duration_s, w, folder, realtime))
    return {"n": n, "rate_hz": rate_hz, "realtime": realtime,
            **{w: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for w, rs in runs.items()}}


def _median_us(call, repeats: int = 3, inner: int = 20) -> float:
    """Median over ``repeats`` of the mean wall time of ``call()``, µs."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            call()
        times.append((time.perf_counter() - t) / inner * 1e6)
    return statistics.median(times)


def encoders(n: int, k: int = 25) -> dict:
    """µs per message: the templates against the protobuf runtime and the SDK's types."""
    import pickle

    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3

    from fleetctl.sinks.foxglove import ViewEncoder
    from fleetctl.sinks.messages import StateEncoder
    from fleetctl.sinks.packed import TickBatch, pack
    from fleetctl.sinks.protobuf import message_class

    probe = _Probe(keep=True)
    run_fleet(ring_fleet(n, rate_hz=100.0), dry_run=True, duration_s=(k - 1) / 100.0, sinks=[probe], force=True,
              handle_signals=False)
    info, records = probe.info, probe.records[:k]
    batch = TickBatch(n, [[*pickle.loads(pack(r, 0))[1:], None] for r in records])
    FleetState = message_class("fleetctl.FleetState")

    def runtime_state() -> None:
        for rec in records:
            m = FleetState(t=rec.t, tick=rec.tick)
            m.reference.x, m.reference.y, m.reference.vx, m.reference.vy = (*rec.ref_p[:2], *rec.ref_v[:2])
            for i, (rid, role) in enumerate(zip(info.ids, info.roles)):
                r = m.robots.add(id=rid, role=role, pose_valid=bool(rec.pose_valid[i]), v=rec.v[i], w=rec.w[i],
                                 saturated=bool(rec.saturated[i]), stopped=bool(rec.stopped[i]))
                r.pose.x, r.pose.y, r.pose.theta = rec.pose[i]
                for name in ("front", "target", "nominal", "repulsive", "u"):
                    point = getattr(r, name)
                    point.x, point.y = getattr(rec, name)[i]
            m.SerializeToString()

    def sdk_transforms() -> None:
        for rec in records:
            stamp, half = Timestamp(*divmod(rec.t_ns, 10**9)), 0.5 * rec.pose[:, 2]
            FrameTransforms(transforms=[
                FrameTransform(timestamp=stamp, parent_frame_id="world", child_frame_id=rid,
                               translation=Vector3(x=p[0], y=p[1], z=0.0),
                               rotation=Quaternion(x=0.0, y=0.0, z=float(np.sin(h)), w=float(np.cos(h))))
                for rid, p, h in zip(info.ids, rec.pose.tolist(), half)]).encode()

    state, tf = StateEncoder(info), ViewEncoder(info.ids, info.roles)
    stamps, pose = batch.ints[:, 1].tolist(), batch.column("pose")
    return {"n": n, "state_template_us": _median_us(lambda: state.many(batch)) / k,
            "state_protobuf_us": _median_us(runtime_state, inner=2) / k,
            "tf_template_us": _median_us(lambda: tf.frame_transforms(stamps, pose)) / k,
            "tf_sdk_us": _median_us(sdk_transforms, inner=2) / k}


def _print(costs: list[dict], rts: list[dict], encoded: list[dict]) -> None:
    print("cost per tick (medians); writer = the writer process's CPU, loop = on_tick on the loop's thread,\n"
          "process = the run's process CPU (loop and sender), baseline: recording off")
    print(f"  {'N':>4} {'rate':>7} {'clock':>9} {'way':>12} {'writer':>9} {'loop':>8} {'process':>10} {'p99 late':>9} "
          f"{'dropped':>8} {'bytes':>7}")
    for c in costs + rts:
        for w in WAYS:
            m, clock = c[w], "wall" if c["realtime"] else "simulated"
            extra = f"{m['writer_us']:>6.0f} µs {m['on_tick_us']:>5.1f} µs" if w != "off" else f"{'':>9} {'':>8}"
            tail = f"{m['dropped']:>8.0f} {m['bytes_per_tick']:>7.0f}" if w != "off" else ""
            print(f"  {c['n']:>4} {c['rate_hz']:>4.0f} Hz {clock:>9} {w:>12} {extra} {m['cpu_us']:>7.0f} µs "
                  f"{m['late_p99_ms']:>6.2f} ms {tail}")
    print("encoders, µs per message (medians of 3, a batch of 25 ticks)")
    for e in encoded:
        print(f"  N = {e['n']:>3}: fleetctl.FleetState template {e['state_template_us']:.1f}, protobuf runtime "
              f"{e['state_protobuf_us']:.1f} ({e['state_protobuf_us'] / e['state_template_us']:.0f}×); "
              f"foxglove.FrameTransforms template {e['tf_template_us']:.1f}, SDK types {e['tf_sdk_us']:.1f} "
              f"({e['tf_sdk_us'] / e['tf_template_us']:.0f}×)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs, one repeat")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    repeats, sim_s, rt_s = (1, 3.0, 3.0) if args.quick else (3, 10.0, 8.0)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        costs = [compare(8, 100.0, 2 * sim_s, repeats, folder, realtime=False),
                 compare(100, 100.0, sim_s, repeats, folder, realtime=False)]
        rts = [compare(8, 500.0, rt_s, repeats, folder, realtime=True),
               compare(100, 100.0, rt_s, repeats, folder, realtime=True)]
    encoded = [encoders(8), encoders(100)]
    if args.json:
        print(json.dumps({"cost": costs, "realtime": rts, "encoders": encoded}, indent=2))
    else:
        _print(costs, rts, encoded)


if __name__ == "__main__":
    main()
