"""fleetctl's benchmarks in one table, each figure beside a baseline measured in the same run.

    .venv/bin/python -m benchmarks [--quick] [--json] [--only tick,pacing,natnet,latency,agents]

- tick: the cost of one tick's work (poses, law, (v, w) mapping, safety gate, sending to
  the simulated links; sinks excluded) on a simulated clock at N = 8, 100, 1000: median
  and p99, against the same tick with an all-pairs (O(N²)) repulsion and distance rule,
  whose commands are checked equal to ours (to 1e-9 relative: sums in another order);
  its CPU time (the thread's, so that other jobs on the machine count less); and the
  law's step alone (``ContainmentLaw.step``, without the runtime's check of its outputs,
  on the very inputs the tick gave it, replayed right after each tick, so that the tick
  and the step alternate and a drift of the machine's speed hits both alike), with the
  tick ÷ step ratio of CPU medians.
- pacing: the loop on the wall clock, 100, 500 and 1000 Hz at N = 8 and 100 Hz at
  N = 1000: achieved rate and lateness p50/p99/max, against a loop that sleeps one
  period after each tick's work.
- natnet: decoding the real NatNet 3.0 captures and synthetic frames of 8 and 100 bodies,
  against the PyPI natnet 0.3.0 on the same bytes (see bench_natnet.py).
- latency: NatNet streamer → fleetctl → AmigoBot emulator on loopback (tools.fakelab):
  from a frame's send to the first command the robot receives from the tick that used it,
  p50/p99, and that less the time the ARIA link held the command for its rate limit;
  fixed-rate and frame-paced (``pacing: frames``) ticks side by side.
- agents: ``run --dry-run --agents --realtime`` at N = 8: each process's CPU per tick
  (agents, world, recorder, router) and messages per tick, beside the central real-time
  run of the same fleet (see bench_agents.py).

Exit status 0 always (figures are for reading; targets are printed beside them).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np
import structlog

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from fleetctl.config.scenarios import scenario_fleet  # noqa: E402
from fleetctl.control import law as law_module  # noqa: E402
from fleetctl.control import geometry as geometry_module  # noqa: E402
from fleetctl.session.adapters import open_adapters  # noqa: E402
from fleetctl.clock import MonotonicClock, SimClock  # noqa: E402
from fleetctl.session.loop import ControlLoop  # noqa: E402
from fleetctl.sinks.base import Sink  # noqa: E402

ROWS: list[dict] = []


def row(section: str, case: str, ours: float, base: float | None, unit: str, target: str = "",
        ok: bool | None = None, base_name: str = "", note: str = "") -> None:
    """One figure beside its baseline; ratio: how many times better ours is (a rate is
    better higher, a time lower)."""
    if base is None or not ours or not base:
        ratio = None
    else:
        ratio = ours / base if unit == "Hz" else base / ours
    ROWS.append({"section": section, "case": case, "ours": ours, "baseline": base, "unit": unit,
                 "ratio": ratio, "target": target, "ok": ok, "baseline_name": base_name, "note": note})


# ------------------------------------------------------------------ tick cost


class _Timing(Sink):
    needs_distances = False  # what a tick costs without a sink that asks for all n² distances

    def __init__(self):
        self.compute, self.late, self.now_ns, self.v, self.w, self.cpu = [], [], [], [], [], []
        self.world = []  # of each tick's CPU, what the simulated world's physics took
        self.cpu_start = self.world_ns = 0

    def on_tick(self, rec):
        self.cpu.append(time.thread_time_ns() - self.cpu_start)
        self.world.append(self.world_ns)
        self.compute.append(rec.compute_s)
        self.late.append(rec.lateness_s)
        self.now_ns.append(rec.now_ns)
        self.v.append(rec.v.copy())
        self.w.append(rec.w.copy())


def _fleet(n: int, rate_hz: float = 100.0):
    return scenario_fleet("ring" if n < 9 else "grid", n, rate_hz)


def _loop(fleet, clock, keep_commands: bool = True):
    source, links, context, _ = open_adapters(fleet, clock, dry_run=True)
    source.start()
    for link in links.values():
        link.connect()
    timing = _Timing()
    timing.sim_world = context.shared.get("sim.world")
    if not keep_commands:
        timing.v = timing.w = _Discard()
    return ControlLoop(fleet, source, links, clock, [timing], log_events=False), timing, source


class _Discard(list):
    def append(self, _):
        pass


def dense_repulsion(z, field, active=None):
    """The law's repulsion over all n² pairs (the textbook form): the baseline."""
    psi = np.zeros_like(z)
    if not field.enabled or len(z) < 2:
        return psi
    idx = np.arange(len(z)) if active is None else np.flatnonzero(active)
    p = z[idx]
    diff = p[:, None, :] - p[None, :, :]
    beta = np.hypot(diff[..., 0], diff[..., 1])
    np.fill_diagonal(beta, np.inf)
    gain = field.epsilon * law_module.rho(beta, field.d, field.width, field.rho_max)
    with np.errstate(divide="ignore", invalid="ignore"):
        unit = np.nan_to_num(diff / beta[..., None])
    psi[idx] = np.einsum("rs,rsk->rk", gain, unit) @ law_module.P_FOCUS.T
    return psi


@contextlib.contextmanager
def all_pairs():
    """The O(N²) tick: all-pairs repulsion, all-pairs distance rule, all distances computed."""
    saved = law_module.repulsion_pairs, geometry_module.DENSE_PAIRS_MAX
    # every pair, whatever N; no distance or pair known to the gate, which searches all pairs itself
    law_module.repulsion_pairs = lambda z, field, active=None: (dense_repulsion(z, field, active), None)
    geometry_module.DENSE_PAIRS_MAX = 10**9
    _Timing.needs_distances = True
    try:
        yield
    finally:
        law_module.repulsion_pairs, geometry_module.DENSE_PAIRS_MAX = saved
        _Timing.needs_distances = False


def _cpu_timed(loop, timing, steps: list | None = None) -> None:
    """Stamp the thread's CPU clock as each tick starts (``_Timing.on_tick`` reads it as the
    tick ends, before the sinks). With ``steps``, right after each tick the law's step alone
    (the unguarded law's ``step``) is replayed on the very inputs that tick gave it, and its
    CPU and wall ns appended: the tick and the step alternate, so a drift of the machine's
    speed hits both alike. The inputs are kept by reference (the loop changes none of them
    before its next tick), so the tick pays only the keeping: one call and an assignment."""
    tick, law = loop._tick, loop.law
    inner, guarded, given = getattr(law, "law", law), law.step, []
    world = timing.sim_world
    advance = world.advance

    def physics(*args):  # the simulated world moving its robots: a lab's world is real
        c0 = time.thread_time_ns()
        advance(*args)
        timing.world_ns += time.thread_time_ns() - c0

    world.advance = physics

    def keep(*args):
        given[:] = args
        return guarded(*args)

    def timed(deadline_ns):
        timing.world_ns = 0
        timing.cpu_start = time.thread_time_ns()
        tick(deadline_ns)
        if steps is not None and given:
            c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
            inner.step(*given)
            w1, c1 = time.perf_counter_ns(), time.thread_time_ns()
            steps.append((c1 - c0, w1 - w0))

    loop._tick = timed
    if steps is not None:
        law.step = keep


def tick_cost(n: int, seconds: float, steps: list | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, list, list]:
    """Per tick after the first (which builds caches): wall µs, CPU µs, the simulated
    world's physics within that CPU (µs), and the commands; with ``steps``, the law's step
    alone after each tick (``_cpu_timed``)."""
    loop, timing, source = _loop(_fleet(n), SimClock())
    _cpu_timed(loop, timing, steps)
    loop.run(seconds)
    source.close()
    return (np.array(timing.compute[1:]) * 1e6, np.array(timing.cpu[1:]) * 1e-3, np.array(timing.world[1:]) * 1e-3,
            timing.v, timing.w)


def bench_tick(quick: bool) -> None:
    targets = {8: 100.0, 1000: 2000.0}
    for n in (8, 100, 1000):
        seconds = (1.0 if n == 1000 else 3.0) if quick else (5.0 if n == 1000 else 20.0)
        steps: list = []
        ours, cpu, physics, v, w = tick_cost(n, seconds, steps)
        law_cpu, law_wall = (np.array(steps[1:]) * 1e-3).T
        with all_pairs():
            base, base_cpu, _, vb, wb = tick_cost(n, seconds if n < 1000 else seconds / 2)
        k = min(len(v), len(vb))
        same = all(np.allclose(a, b, rtol=1e-9, atol=1e-12) for a, b in zip(v[:k] + w[:k], vb[:k] + wb[:k]))
        med, p99 = float(np.median(ours)), float(np.percentile(ours, 99))
        t = targets.get(n)
        row("tick", f"N = {n:4d} median", med, float(np.median(base)), "µs",
            f"≤ {t:g} µs" + (", ≥ 20× all-pairs" if n == 1000 else "") if t else "",
            None if t is None else med <= t and (n != 1000 or np.median(base) / med >= 20), "all-pairs tick",
            "same commands" if same else "COMMANDS DIFFER")
        row("tick", f"N = {n:4d} p99", p99, float(np.percentile(base, 99)), "µs", base_name="all-pairs tick")
        row("tick", f"N = {n:4d} CPU median", float(np.median(cpu)), float(np.median(base_cpu)), "µs",
            base_name="all-pairs tick")
        row("tick", f"N = {n:4d} law step alone median", float(np.median(law_wall)), None, "µs",
            note=f"CPU {np.median(law_cpu):.1f} µs")
        if n == 8:  # the runtime's tick, the simulated world's physics (a dry run's stand-in for a lab) left out
            own = float(np.median(cpu - physics))
            row("tick", f"N = {n:4d} CPU median, the sim world's physics left out", own, None, "µs",
                note=f"the physics: {np.median(physics):.1f} µs")
            ratio = own / float(np.median(law_cpu))
            row("tick", f"N = {n:4d} tick ÷ law step (CPU)", ratio, None, "×", "≤ 2×", ratio <= 2.0,
                note=f"{np.median(cpu) / np.median(law_cpu):.2f}× with the sim world's physics")


# ------------------------------------------------------------------ pacing


def paced(n: int, rate_hz: float, seconds: float) -> dict:
    loop, timing, source = _loop(_fleet(n, rate_hz), MonotonicClock(), keep_commands=False)
    loop.run(seconds)
    source.close()
    late = np.array(timing.late[1:]) * 1e3
    span = (timing.now_ns[-1] - timing.now_ns[1]) * 1e-9
    return {"rate": (len(timing.now_ns) - 2) / span, "p50": float(np.percentile(late, 50)),
            "p99": float(np.percentile(late, 99)), "max": float(late.max())}


def sleep_period(n: int, rate_hz: float, seconds: float) -> dict:
    """The naive loop: the tick's work, then time.sleep(period). Lateness against the
    schedule it means to keep (start + k periods)."""
    loop, timing, source = _loop(_fleet(n, rate_hz), SimClock(), keep_commands=False)
    period, ticks, starts = 1.0 / rate_hz, max(2, round(seconds * rate_hz)), []
    for _ in range(ticks):
        starts.append(time.monotonic())
        loop.step(loop.clock.now_ns())
        loop.clock.advance(loop.period_ns)
        time.sleep(period)
    loop.stop_all(_ending())
    source.close()
    late = (np.array(starts) - starts[0] - np.arange(ticks) * period) * 1e3
    return {"rate": (ticks - 1) / (starts[-1] - starts[0]), "p50": float(np.percentile(late, 50)),
            "p99": float(np.percentile(late, 99)), "max": float(late.max())}


def _ending():
    from fleetctl.reasons import End, Ending

    return Ending(End.DURATION)


def bench_pacing(quick: bool) -> None:
    seconds = 1.5 if quick else 5.0
    for n, rate in ((8, 100.0), (8, 500.0), (8, 1000.0), (1000, 100.0)):
        ours, naive = paced(n, rate, seconds), sleep_period(n, rate, seconds)
        case = f"N = {n:4d} at {rate:4.0f} Hz"
        holds = ours["rate"] >= 0.99 * rate
        target = "holds" + (", p99 < 0.3 ms" if (n, rate) == (8, 1000.0) else "")
        ok = holds and (ours["p99"] < 0.3 if (n, rate) == (8, 1000.0) else True)
        if (n, rate) in ((8, 1000.0), (1000, 100.0)):
            ok_target = ok
        else:
            target, ok_target = "", None
        row("pacing", case + " rate", ours["rate"], naive["rate"], "Hz", target, ok_target, "sleep(period) loop")
        for q in ("p50", "p99", "max"):
            row("pacing", case + f" late {q}", ours[q], naive[q], "ms", base_name="sleep(period) loop")


# ------------------------------------------------------------------ natnet


def bench_natnet(quick: bool) -> None:
    try:
        from benchmarks import bench_natnet as bn
    except ImportError as exc:  # natnet 0.3.0 is a benchmark-only dependency
        row("natnet", f"skipped: {exc}", math.nan, None, "")
        return
    from fleetctl_adapters.natnet import decode_frame
    from fleetctl_adapters.natnet.layout import layout_for

    rounds = 11 if quick else 41
    lay = layout_for((3, 0))

    def ours(p: bytes):
        return decode_frame(p, lay)

    real = [(bn.DATA / name).read_bytes() for name in bn.REAL]
    r = bn.compare_us({"ours": ours, "peer": bn.peer_decode}, real, rounds)
    o, t = r["ours"][0], r["peer"][0]
    row("natnet", "real 3.0 captures", o, t, "µs/frame", "≥ 25×", t / o >= 25, "natnet 0.3.0",
        note="medians")
    for n in (8, 100):
        r = bn.compare_us({"ours": ours, "peer": bn.peer_decode}, [bn.synthetic_frame(n)], rounds)
        o, t = r["ours"][0], r["peer"][0]
        row("natnet", f"{n:3d} bodies", o, t, "µs/frame", "≥ 20×", t / o >= 20, "natnet 0.3.0",
            note="medians")


# ------------------------------------------------------------------ latency


def bench_latency(quick: bool) -> None:
    from benchmarks.latency import side_by_side

    seconds = 3.0 if quick else 8.0
    both = side_by_side(seconds)
    fixed, paced = both["fixed"], both["frames"]
    base = f"fixed {fixed['rate_hz']:g} Hz ticks, same run"
    for q in ("p50", "p99"):  # added: transit, decode, tick, write, less the ARIA rate limit's wait
        row("latency", f"frame → command {q}, frame-paced", paced["added_" + q], fixed["added_" + q], "ms",
            "p99 ≤ 1 ms" if q == "p99" else "", paced["added_p99"] <= 1.0 if q == "p99" else None, base,
            note=f"{paced['samples']} / {fixed['samples']} frames; less the rate limit's wait")
    for q in ("p50", "p99"):  # the parts of the above, and the figure with the rate limit's wait
        row("latency", f"  with the ARIA rate limit's wait {q}", paced["total_" + q], fixed["total_" + q], "ms")
        row("latency", f"  wait for the tick {q}", paced["wait_" + q], fixed["wait_" + q], "ms")
        row("latency", f"  transit+decode+tick+write {q}", paced["own_" + q], fixed["own_" + q], "ms")


# ------------------------------------------------------------------ agents


def bench_agents(quick: bool) -> None:
    import os

    from benchmarks.bench_agents import fleet_cost

    got = fleet_cost(8, quick)
    n, a, central = got["size"], got["agents"], got["central"]["cpu_ms_per_tick"]
    cpu = a["cpu_ms_per_tick"]
    per_agent = {k: v for k, v in cpu.items() if k.startswith("agent/")}
    worst, mean = max(per_agent.values()), sum(per_agent.values()) / len(per_agent)
    row("agents", f"N = {n} agent CPU/tick, worst", worst, central, "ms", "≤ ½ central", worst <= central / 2,
        "central run, whole fleet", note=max(per_agent, key=per_agent.get))
    row("agents", f"N = {n} agent CPU/tick, mean", mean, central, "ms", base_name="central run, whole fleet")
    for role in ("world", "recorder", "router"):
        row("agents", f"N = {n} {role} CPU/tick", cpu[role], central, "ms", base_name="central run, whole fleet")
    puts = sum(a["messages_per_tick"].values())
    row("agents", f"N = {n} messages/tick", puts, None, "msgs", f"≤ 2N + 1 = {2 * n + 1}", puts <= 2 * n + 1,
        note=", ".join(f"{k} {v:.2f}" for k, v in a["messages_per_tick"].items()))
    row("agents", f"N = {n} CPU per message", sum(cpu.values()) / puts if puts else math.nan, None, "ms",
        note=f"{a['bytes_per_tick'] / puts if puts else math.nan:.0f} bytes each")
    cores = os.cpu_count() or 1
    row("agents", f"N = {n} total cores", a["cores"], got["central"]["cores"], "cores", f"≤ ⅔ of {cores} cores",
        a["cores"] <= 2 * cores / 3, "central run")
    row("agents", f"N = {n} ticks skipped", a["skipped"], None, "ticks", "0 (holds 100 Hz)", a["skipped"] == 0,
        note=f"of {a['agent_ticks']}; lateness p99 {a['lateness_ms_p99']:.2f} ms")


# ------------------------------------------------------------------ the table

SECTIONS = {"tick": bench_tick, "pacing": bench_pacing, "natnet": bench_natnet, "latency": bench_latency,
            "agents": bench_agents}


def _fmt(x) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and math.isnan(x):
        return "n/a"
    return f"{x:.3f}" if abs(x) < 10 else f"{x:.1f}" if abs(x) < 1000 else f"{x:.0f}"


def table(rows: list[dict]) -> str:
    head = f"{'section':8} {'case':32} {'ours':>10} {'baseline':>10} {'unit':9} {'ratio':>7}  {'target':28} ok"
    out = [head, "-" * len(head)]
    for r in rows:
        ratio = "" if r["ratio"] is None else f"{r['ratio']:.1f}×"
        ok = "" if r["ok"] is None else ("yes" if r["ok"] else "NO")
        names = [x for x in (r["baseline_name"], r["note"]) if x]
        note = f"  ({'; '.join(names)})" if names else ""
        out.append(f"{r['section']:8} {r['case']:32} {_fmt(r['ours']):>10} {_fmt(r['baseline']):>10} "
                   f"{r['unit']:9} {ratio:>7}  {r['target']:28} {ok}{note}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="CI-sized runs (seconds, not minutes)")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON instead of the table")
    parser.add_argument("--only", default=",".join(SECTIONS), help="comma list of sections: " + ", ".join(SECTIONS))
    args = parser.parse_args(argv)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    for name in args.only.split(","):
        if name not in SECTIONS:
            parser.error(f"unknown section {name!r}")
        SECTIONS[name](args.quick)
    if args.json:
        print(json.dumps({"python": sys.version.split()[0], "rows": ROWS}, indent=1))
    else:
        print(f"fleetctl benchmarks (CPython {sys.version.split()[0]}{', quick' if args.quick else ''})")
        print(table(ROWS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
