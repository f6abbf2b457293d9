"""NatNet decoder benchmark: ours against the PyPI peer natnet 0.3.0, same bytes, one run.

    .venv/bin/python benchmarks/bench_natnet.py [--rounds 41]

1. The real NatNet 3.0 frames of ../shared/data/natnet (Motive 2.1): µs per frame for
   our decoder and for natnet 0.3.0, and the ratio (target: ours >= 25x faster).
2. NatNet 3.0 frames of 8 and of 100 rigid bodies (built by the streamer's encoder):
   µs per frame for both (target: >= 20x at both), and for our whole receive path
   (decode, planar mapping of every body, PoseFrame).

The decoders take turns, one batch of about 10 ms each per round, so a load that comes
and goes on a shared machine weighs on both alike. Each figure is the median over
``--rounds`` rounds of the CPU time per frame (the fastest round is printed beside it).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import natnet
import structlog
from natnet.packet_buffer import PacketBuffer

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # for tools.natnet_streamer

from fleetctl_adapters.natnet import NatNetPoseSource, decode_frame  # noqa: E402
from fleetctl_adapters.natnet.layout import layout_for  # noqa: E402

from tools.natnet_streamer import BodyState, FrameContent, encode_frame  # noqa: E402

#: The captures (read in place, never copied); FLEETCTL_NATNET_DATA points elsewhere.
DATA = Path(os.environ.get("FLEETCTL_NATNET_DATA",
                           ROOT.parent / "shared" / "data" / "natnet" / "python_natnet" / "test_data"))
REAL = ["mocapframe_packet_v3.bin", "mocapframe_packet_occluded_v3.bin"]
PEER_VERSION = natnet.Version(3, 0, 0, 0)


def peer_decode(packet: bytes):
    """natnet 0.3.0 on raw bytes (natnet.md §8.1): skip the 4-byte header."""
    buf = PacketBuffer(packet)
    buf.pointer = 4
    return natnet.DataFrame.read_from_buffer(buf, PEER_VERSION)


def compare_us(decoders: dict[str, Callable], packets: list[bytes], rounds: int
               ) -> dict[str, tuple[float, float]]:
    """Per decoder: (median, fastest) CPU µs per frame over ``rounds`` interleaved rounds."""
    def batch(fn, number: int) -> float:
        t0 = time.process_time_ns()
        for _ in range(number):
            for p in packets:
                fn(p)
        return (time.process_time_ns() - t0) / number / len(packets) / 1e3

    numbers = {name: max(1, int(10_000 / max(batch(fn, 1) * len(packets), 0.01)))
               for name, fn in decoders.items()}  # about 10 ms a batch
    samples: dict[str, list[float]] = {name: [] for name in decoders}
    for _ in range(rounds):
        for name, fn in decoders.items():
            samples[name].append(batch(fn, numbers[name]))
    return {name: (statistics.median(v), min(v)) for name, v in samples.items()}


def synthetic_frame(n_bodies: int) -> bytes:
    bodies = [BodyState(k + 1, (0.1 * k, 0.2, -0.05 * k), (0.0, math.sin(0.1 * k), 0.0,
                                                           math.cos(0.1 * k)))
              for k in range(n_bodies)]
    return encode_frame("3.0", FrameContent(1000, bodies, timestamp=12.5, mid_exposure=10**12,
                                            data_received=10**12 + 15_000,
                                            transmit=10**12 + 18_000))


def receive_path(n_bodies: int):
    """Our full per-frame work in the receive thread, without sockets."""
    import types

    from fleetctl import AdapterContext, MonotonicClock

    robots = [types.SimpleNamespace(id=f"R{k}", body=str(k + 1)) for k in range(n_bodies)]
    ctx = AdapterContext(fleet=types.SimpleNamespace(robots=robots), clock=MonotonicClock())
    source = NatNetPoseSource({"clock_frequency_hz": 3_312_787}, ctx)
    source._resolve()
    source._sequence.accept = lambda *frame: True  # every repeat is "new"
    lay = layout_for((3, 0))
    t = [0]

    def work(packet: bytes) -> None:
        t[0] += 8_333_333
        source._on_frame(decode_frame(packet, lay), 10**12 + t[0])

    return work


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=41)
    args = parser.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(40))
    real = [(DATA / name).read_bytes() for name in REAL]
    lay = layout_for((3, 0))

    def ours(p: bytes):
        return decode_frame(p, lay)

    r = compare_us({"ours": ours, "peer": peer_decode}, real, args.rounds)
    (o, o_min), (t, t_min) = r["ours"], r["peer"]
    print(f"NatNet decoder benchmark (CPython {sys.version.split()[0]}, CPU time per frame, "
          f"median [fastest] of {args.rounds} interleaved rounds)")
    print(f"real NatNet 3.0 frames ({len(real)} captures, {', '.join(str(len(p)) for p in real)} B):")
    print(f"  ours          {o:8.2f} us/frame  [{o_min:.2f}]")
    print(f"  natnet 0.3.0  {t:8.2f} us/frame  [{t_min:.2f}]")
    print(f"  ratio         {t / o:8.1f}x faster (target >= 25x)")
    ok = t / o >= 25
    print("synthetic NatNet 3.0 frames (target >= 20x):")
    print(f"  {'bodies':>6} {'bytes':>6} {'ours':>10} {'natnet':>10} {'ratio':>7} {'receive path':>13}")
    for n in (8, 100):
        packet = [synthetic_frame(n)]
        r = compare_us({"ours": ours, "peer": peer_decode, "path": receive_path(n)}, packet,
                       max(5, args.rounds // 2))
        o, t, path = r["ours"][0], r["peer"][0], r["path"][0]
        print(f"  {n:>6} {len(packet[0]):>6} {o:>7.2f} us {t:>7.1f} us {t / o:>6.1f}x {path:>10.1f} us")
        ok = ok and t / o >= 20
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
