"""Frame-to-command latency over the real protocols on loopback.

A fake lab (``tools.fakelab``: a NatNet streamer and one AmigoBot emulator per robot of
config/lab4.yaml) in a process of its own, as Motive and the robots are other hosts, and
fleetctl's real adapters (NatNet pose source, ARIA links) in this one, on the wall clock
(the host's monotonic clock is both processes'). For every frame the loop used, in the
first tick that used it:

    sent   the streamer sent the frame (its send time, host monotonic)
    recv   fleetctl's NatNet client received it (PoseFrame.receive_ns)
    tick   the tick that first used it started (TickRecord.now_ns)
    done   that tick handed its last command to its link (the link's send returned)
    cmd    the robot received its first command after ``done`` (emulator's log)

``total`` = cmd − sent. The ARIA link writes setpoints at most ``command_rate_hz`` times a
second within the serial byte budget, so ``cmd − done`` is mostly the rate limit's wait;
its smallest value over the run is the write itself (loopback and the emulator). So the
latency fleetctl adds, less the rate limit, is ``added`` = (done − sent) + min(cmd − done).
``done − sent`` still holds the wait for the tick: up to one period at a fixed rate, the
loop's wake-up when the ticks are paced by the frames (``pacing: frames``). It is reported
too, as ``wait``, and ``added − wait`` is what fleetctl's code costs on the way. One run
measures both pacings, one after the other, on fresh fake labs.

    .venv/bin/python -m benchmarks.latency [--seconds 5] [--rate 100] [--mocap 120]
"""

from __future__ import annotations

import argparse
import bisect
import logging
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np
import structlog
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from fleetctl.config import parse_fleet  # noqa: E402
from fleetctl.session.adapters import open_adapters  # noqa: E402
from fleetctl.clock import MonotonicClock  # noqa: E402
from fleetctl.session.loop import ControlLoop  # noqa: E402
from fleetctl.session.run import REALTIME_SWITCH_INTERVAL_S  # noqa: E402
from fleetctl.sinks.base import Sink  # noqa: E402


class _Stamped:
    """A robot link that notes when its newest command was handed over (``send`` returned)."""

    def __init__(self, link):
        self.link, self.sent_ns = link, 0

    def send(self, v: float, w: float) -> None:
        self.link.send(v, w)
        self.sent_ns = time.monotonic_ns()

    def __getattr__(self, name: str):
        return getattr(self.link, name)


class _Ticks(Sink):
    needs_distances = False

    def __init__(self, links: list[_Stamped]):
        self.links = links
        self.rows: list[tuple[int, int, int, int]] = []  # frame number, receive ns, tick ns, done ns

    def on_tick(self, rec):  # after the tick's sends: the last one is its commands' hand-over
        if rec.frame is not None and rec.frame.frame_number > 0:
            self.rows.append((rec.frame.frame_number, rec.frame.receive_ns, rec.now_ns,
                              max(link.sent_ns for link in self.links)))


def frame_to_command(seconds: float = 5.0, rate_hz: float | None = None, mocap_hz: float = 120.0,
                     pacing: str = "fixed") -> dict:
    """Run lab4 on the fake lab for ``seconds``; latency percentiles in ms (see the module).
    ``pacing: frames`` ticks as each frame arrives, expecting ``mocap_hz`` frames a second.
    The fake lab runs in a process of its own, as Motive and the robots are other hosts."""
    data = yaml.safe_load((ROOT / "config" / "lab4.yaml").read_text())
    if pacing == "frames":
        data.update(pacing="frames", rate_hz=mocap_hz)
    elif rate_hz:
        data["rate_hz"] = rate_hz
    here, there = multiprocessing.get_context("spawn").Pipe()
    lab = multiprocessing.get_context("spawn").Process(target=_fake_lab, args=(data, mocap_hz, there),
                                                       name="fakelab", daemon=True)
    lab.start()
    try:
        fleet = parse_fleet(yaml.safe_dump(here.recv()), "<fake lab>")[0]
        ticks = _run_loop(fleet, seconds)
        here.send("done")
        sent, commands = here.recv()
    finally:
        lab.join(60.0)
        if lab.is_alive():
            lab.kill()
    return {"pacing": pacing, "rate_hz": fleet.rate_hz, **_figures(ticks, sent, sorted(commands))}


def _fake_lab(data: dict, mocap_hz: float, conn) -> None:
    """The fake lab's process: its fleet file out, then (once told) what it sent and received:
    each frame's send time and every command's arrival at a robot (host monotonic ns)."""
    from tools.fakelab import FakeLab

    lab = FakeLab(data, mocap_hz=mocap_hz).start()
    try:
        conn.send(lab.fleet_data())
        conn.recv()
        sent = {f.frame_number: f.send_ns for f in lab.streamer.sent}
        commands = [round(c.t * 1e9) for robot in lab.robots.values() for c in robot.core.log
                    if c.name in ("VEL", "RVEL", "VEL2")]
    finally:
        lab.close()
    conn.send((sent, commands))


def side_by_side(seconds: float = 5.0, rate_hz: float | None = None, mocap_hz: float = 120.0) -> dict:
    """The same measurement at the fleet's fixed rate, then paced by the frames."""
    return {"fixed": frame_to_command(seconds, rate_hz, mocap_hz),
            "frames": frame_to_command(seconds, None, mocap_hz, pacing="frames")}


def _run_loop(fleet, seconds: float) -> _Ticks:
    """The fleet's loop on its real adapters (NatNet, ARIA) for ``seconds`` of wall time,
    with the GIL switch interval of a real run (``fleetctl run`` sets it)."""
    sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
    clock = MonotonicClock()
    source, links, _, _ = open_adapters(fleet, clock, dry_run=False)
    source.start()
    try:
        for link in links.values():
            link.connect()
        stamped = {rid: _Stamped(link) for rid, link in links.items()}
        ticks = _Ticks(list(stamped.values()))
        ControlLoop(fleet, source, stamped, clock, [ticks], log_events=False).run(seconds)
    finally:
        source.close()
    return ticks


def _figures(ticks: _Ticks, sent: dict[int, int], commands: list[int]) -> dict:
    """Percentiles of each stretch, from the ticks, the frames' send times and the commands."""
    first: dict[int, tuple] = {}
    for row in ticks.rows:
        first.setdefault(row[0], row)
    samples = []
    for number, (_, recv, tick, done) in sorted(first.items()):
        j = bisect.bisect_left(commands, done)
        if number in sent and j < len(commands):
            samples.append((sent[number], recv, tick, done, commands[j]))
    s = np.array(samples, dtype=np.int64)
    if len(s) == 0:
        raise RuntimeError("no frame reached a robot as a command")
    sent_, recv, tick, done, cmd = s.T
    write = (cmd - done).min()
    total, added, wait = (cmd - sent_) * 1e-6, (done - sent_ + write) * 1e-6, (tick - recv) * 1e-6
    own = added - wait
    out = {"samples": len(s), "write_ms": write * 1e-6}
    for name, x in (("total", total), ("added", added), ("wait", wait), ("own", own),
                    ("transit", (recv - sent_) * 1e-6), ("compute", (done - tick) * 1e-6)):
        out[name + "_p50"] = float(np.percentile(x, 50))
        out[name + "_p99"] = float(np.percentile(x, 99))
    return out


_ROWS = (("total", "frame sent → first command at the robot"),
         ("added", "the same, less the ARIA rate limit's wait"),
         ("wait", "  of which: waiting for the tick"),
         ("own", "  of which: NatNet transit, decode, compute, send, write"),
         ("transit", "  (streamer → NatNet client)"), ("compute", "  (tick start → commands handed over)"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="each pacing's run, s")
    parser.add_argument("--rate", type=float, default=None, help="fixed loop rate, Hz (default: lab4's)")
    parser.add_argument("--mocap", type=float, default=120.0, help="mocap frames a second (120)")
    args = parser.parse_args(argv)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    both = side_by_side(args.seconds, args.rate, args.mocap)
    fixed, paced = both["fixed"], both["frames"]
    print(f"{args.mocap:g} frames/s; ms p50 / p99; fixed {fixed['rate_hz']:g} Hz ({fixed['samples']} frames) "
          f"and frame-paced ({paced['samples']} frames)")
    print(f"  {'':58} {'fixed':>19}   {'frame-paced':>19}")
    for name, what in _ROWS:
        cells = [f"{r[name + '_p50']:8.3f} / {r[name + '_p99']:8.3f}" for r in (fixed, paced)]
        print(f"  {what:58} {cells[0]}   {cells[1]}")
    met = "met" if paced["added_p99"] <= 1.0 else "MISSED"
    print(f"target: frame-paced added latency p99 ≤ 1 ms: {met} ({paced['added_p99']:.3f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
