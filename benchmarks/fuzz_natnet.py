"""Fuzz the NatNet decoder with mutated datagrams: only documented errors may occur.

    .venv/bin/python benchmarks/fuzz_natnet.py            # 10^6 datagrams (a few minutes)
    .venv/bin/python benchmarks/fuzz_natnet.py --quick    # 10^4
    .venv/bin/python benchmarks/fuzz_natnet.py -n 200000 --seed 7

Seeds: every real capture in ../shared/data/natnet (read in place, never copied; see
its README), decoded with the version it was captured in, plus synthetic frames,
model definitions and server info of every layout from 2.5 to 4.2 (built with the
streamer's encoder, which is written from natnet.md apart from the decoder). Each
datagram is a seed damaged by 1-4 random mutations (bytes, int32 fields set to
edge values, cuts, inserts, deletes, duplicated spans; half the time the header's
length is made consistent so the damage reaches the body), decoded with its own
version or, one time in five, another one.

``decode_packet`` must return a message or raise ``DecodeError`` with a kind in
``ERROR_KINDS`` (protocol.py); a decoded frame must account for every byte and
its on-demand sections must decode or raise the same documented error. Anything
else is a failure: the script prints the datagram in hex and exits 1. At the end
it prints the outcomes by kind, and the time.
"""

from __future__ import annotations

import argparse
import random
import struct
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # for tools.natnet_streamer

from fleetctl_adapters.natnet.decode import FrameOfData  # noqa: E402
from fleetctl_adapters.natnet.dispatch import decode_packet  # noqa: E402
from fleetctl_adapters.natnet.protocol import ERROR_KINDS, DecodeError, Version  # noqa: E402

from tools.natnet_streamer import (  # noqa: E402
    BodyState,
    FrameContent,
    encode_frame,
    encode_model_definitions,
    encode_server_info,
)

DATA = ROOT.parent / "shared" / "data" / "natnet"
VERSIONS = [Version(*v) for v in ((2, 5), (2, 6), (2, 7), (2, 9), (2, 10), (2, 11), (3, 0),
                                  (3, 1), (4, 0), (4, 1), (4, 2))]
EDGE_INTS = (-1, 0, 1, 2, 3, 255, 256, 65535, 65536, 2**31 - 1, -(2**31), 10_000, 38, 12)
SECTIONS = ("marker_sets", "other_markers", "skeletons", "assets", "labeled_markers",
            "force_plates", "devices")


def capture_version(path: Path) -> Version:
    """The NatNet version each capture was recorded in (the data README's tables)."""
    name = path.name
    for motive, natnet in (("1.5.0", (2, 5)), ("1.7.2", (2, 7)), ("1.9.0", (2, 9))):
        if motive in name:
            return Version(*natnet)
    return Version(2, 10) if name.endswith("_v2.bin") else Version(3, 0)


def seeds() -> list[tuple[bytes, Version]]:
    out = [(p.read_bytes(), capture_version(p)) for p in sorted(DATA.rglob("*.bin"))]
    if not out:
        raise SystemExit(f"no captures under {DATA} (see its README)")
    bodies = [BodyState(k, (0.1 * k, 0.2, -0.3), (0.0, 0.38, 0.0, 0.92), 0.0005, k % 2 == 0)
              for k in range(1, 4)]
    rich = FrameContent(
        frame_number=4242, bodies=bodies, marker_sets=[("amigo1", [(0.1, 0.2, 0.3)] * 3), ("all", [])],
        other_markers=[(1.0, 2.0, 3.0)] * 2,
        labeled_markers=[((1 << 16) | k, (0.1, 0.2, 0.3), 0.014, 10, 0.0002) for k in range(4)],
        timestamp=12.5, mid_exposure=10**9, data_received=10**9 + 15_000, transmit=10**9 + 18_000,
        params=0x02, software_latency=0.004)
    for v in VERSIONS:
        text = f"{v.major}.{v.minor}"
        out += [(encode_frame(text, rich), v), (encode_frame(text, FrameContent(7)), v),
                (encode_model_definitions(text, [("amigo1", 1), ("amigo2", 2)]), v),
                (encode_server_info(text, clock_frequency=10**7), v)]
    return out


def mutate(rng: random.Random, seed: bytes) -> bytes:
    data = bytearray(seed)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(7)
        pos = rng.randrange(len(data) + 1)
        if op == 0 and pos < len(data):
            data[pos] = rng.randrange(256)
        elif op == 1 and pos < len(data):
            data[pos] ^= 1 << rng.randrange(8)
        elif op == 2 and pos + 4 <= len(data):
            struct.pack_into("<i", data, pos, rng.choice(EDGE_INTS))
        elif op == 3:
            del data[pos:]
        elif op == 4:
            data[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif op == 5:
            del data[pos:pos + rng.randint(1, 8)]
        else:
            span = data[pos:pos + rng.randint(1, 40)]
            data[pos:pos] = span
    if len(data) >= 4 and rng.random() < 0.5:  # a consistent header lets the damage reach the body
        struct.pack_into("<H", data, 2, min(len(data) - 4, 0xFFFF))
    return bytes(data)


def check(datagram: bytes, version: Version | None) -> str:
    """The outcome's name; raises AssertionError on anything undocumented."""
    try:
        msg = decode_packet(datagram, version)
    except DecodeError as exc:
        assert exc.kind in ERROR_KINDS, f"undocumented error kind {exc.kind!r}"
        return f"error: {exc.kind}"
    if isinstance(msg, FrameOfData):
        assert msg.size == len(datagram), "a frame that does not account for every byte"
        for name in SECTIONS:
            try:
                getattr(msg, name)
            except DecodeError as exc:
                assert exc.kind in ERROR_KINDS, f"undocumented error kind {exc.kind!r}"
    return f"ok: {type(msg).__name__}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-n", type=int, default=1_000_000, help="datagrams to try (10^6)")
    parser.add_argument("--quick", action="store_true", help="10^4 datagrams")
    parser.add_argument("--seed", type=int, default=1, help="random seed (1)")
    args = parser.parse_args(argv)
    n = 10_000 if args.quick else args.n
    rng = random.Random(args.seed)
    pool = seeds()
    outcomes: Counter[str] = Counter()
    t0 = time.perf_counter()
    for k in range(n):
        seed, version = rng.choice(pool)
        if rng.random() < 0.2:
            version = rng.choice(VERSIONS)
        datagram = mutate(rng, seed)
        try:
            outcomes[check(datagram, version)] += 1
        except Exception as exc:  # the very thing this script looks for
            print(f"FAILURE at datagram {k} (version {version}): {type(exc).__name__}: {exc}\n"
                  f"{datagram.hex()}", file=sys.stderr)
            return 1
    elapsed = time.perf_counter() - t0
    print(f"{n} mutated datagrams from {len(pool)} seeds (real captures and synthetic "
          f"2.5-4.2) in {elapsed:.1f} s ({elapsed / n * 1e6:.1f} µs each, mutation included)")
    for name, count in sorted(outcomes.items(), key=lambda kv: -kv[1]):
        print(f"  {name:32s} {count:9d}  {count / n:7.2%}")
    print("only documented errors: yes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
