"""NatNet decoder benchmark: ours against the PyPI peer natnet 0.3.0, same bytes, one run.

    .venv/bin/python benchmarks/bench_natnet.py [--repeat 7]

1. The real NatNet 3.0 frames of ../shared/data/natnet (Motive 2.1): µs per frame for
   our decoder and for natnet 0.3.0, and the ratio (target: ours >= 10x faster).
2. NatNet 3.0 frames of 8 and of 100 rigid bodies (built by the streamer's encoder):
   µs per frame for both, and for our whole receive path (decode, planar mapping of
   every body, PoseFrame).
Each figure is the best of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import timeit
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


def per_frame_us(fn, packets: list[bytes], repeat: int) -> float:
    """Best-of-``repeat`` µs per frame of ``fn`` over ``packets``."""
    def run():
        for p in packets:
            fn(p)
    once = timeit.timeit(run, number=1)
    number = max(1, int(0.2 / max(once, 1e-7)))
    best = min(timeit.repeat(run, number=number, repeat=repeat))
    return best / number / len(packets) * 1e6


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
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(40))
    real = [(DATA / name).read_bytes() for name in REAL]
    lay = layout_for((3, 0))

    ours = per_frame_us(lambda p: decode_frame(p, lay), real, args.repeat)
    peer = per_frame_us(peer_decode, real, args.repeat)
    print(f"NatNet decoder benchmark (CPython {sys.version.split()[0]}, best of {args.repeat})")
    print(f"real NatNet 3.0 frames ({len(real)} captures, {', '.join(str(len(p)) for p in real)} B):")
    print(f"  ours          {ours:8.2f} us/frame")
    print(f"  natnet 0.3.0  {peer:8.2f} us/frame")
    print(f"  ratio         {peer / ours:8.1f}x faster (target >= 10x)")
    print("synthetic NatNet 3.0 frames:")
    print(f"  {'bodies':>6} {'bytes':>6} {'ours':>10} {'natnet':>10} {'ratio':>7} {'receive path':>13}")
    for n in (8, 100):
        packet = [synthetic_frame(n)]
        o = per_frame_us(lambda p: decode_frame(p, lay), packet, args.repeat)
        t = per_frame_us(peer_decode, packet, args.repeat)
        r = per_frame_us(receive_path(n), packet, args.repeat)
        print(f"  {n:>6} {len(packet[0]):>6} {o:>7.2f} us {t:>7.1f} us {t / o:>6.1f}x {r:>10.1f} us")
    return 0 if peer / ours >= 10 else 1


if __name__ == "__main__":
    sys.exit(main())
