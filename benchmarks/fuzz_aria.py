"""Fuzz the ARIA frame receiver with mutated, truncated and junk-laced robot streams.

    .venv/bin/python benchmarks/fuzz_aria.py [--streams N] [--quick] [--seed S]

Each stream is a run of real robot-to-client frames (SIPs of both AmigoBot
firmwares with sonar readings, SYNC echoes, the SYNC2 reply, a CONFIGpac, a reset
packet), then either

* laced: stray headers and header-free junk between the frames, fed in random
  chunks with timestamps and pauses. aria-protocol.md §5 and the receiver promise
  every frame back, in order, unless the junk itself forged a valid frame; or
* mutated: bit flips, dropped, duplicated and inserted bytes, a truncated tail.
  Only the documented outcomes are asserted: no exception, a bounded buffer, and
  every delivered payload a checksum-valid frame's that a robot could have sent.

Prints the counts (streams, bytes, frames, every receiver counter) and the time;
exits non-zero on the first broken promise.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from dataclasses import asdict, fields

from fleetctl_adapters.aria.packet import MAX_PAYLOAD, frame, plausible_server_frame
from fleetctl_adapters.aria.receiver import PacketReceiver, ReceiverStats


def sip(rng: random.Random, amigo_sh: bool) -> bytes:
    """A SIP (§4) with random fields and 0-8 sonar readings."""
    readings = rng.randint(0, 8)
    body = bytes([rng.choice((0x32, 0x33))]) + rng.randbytes(18) + bytes([readings])
    body += b"".join(bytes([rng.randint(0, 7)]) + rng.randbytes(2) for _ in range(readings))
    body += rng.randbytes(5)  # GRIP_STATE .. DIGOUT
    if amigo_sh:
        body += rng.randbytes(3)  # BATTERYX10, CHARGESTATE
    return frame(body)


FIXED = [
    bytes.fromhex("FAFB03000000"),  # SYNC0 echo
    bytes.fromhex("FAFB03010001"),  # SYNC1 echo
    bytes.fromhex("FAFB19024D696E69456D750050696F6E65657200616D69676F005544"),  # worked example 7
    frame(b"\x20Pioneer\0amigo\0SIM\0\0" + bytes(range(60))),  # CONFIGpac-shaped
    frame(b"\xff"),  # reset
]


def real_frames(rng: random.Random) -> list[bytes]:
    out = []
    for _ in range(rng.randint(1, 8)):
        r = rng.random()
        out.append(sip(rng, rng.random() < 0.5) if r < 0.85 else rng.choice(FIXED))
    return out


def stray(rng: random.Random) -> bytes:
    """Junk without a valid frame of its own: stray headers, header-free bytes."""
    kind = rng.randrange(5)
    if kind == 0:
        return b"\xfa\xfb" + bytes([rng.randrange(256)])  # a false header, count from anywhere
    if kind == 1:  # a false header of a plausible type
        return b"\xfa\xfb" + bytes([rng.randint(3, 200), rng.choice((0x00, 0x02, 0x20, 0x32, 0x33))])
    if kind == 2:
        return rng.choice((b"\xfa", b"\xfa\xfa", b"\xfa\xfb", b"WMS2\r"))
    if kind == 3:
        return rng.randbytes(rng.randint(0, 12)).replace(b"\xfa", b"\x00")
    return b""


def mutate(rng: random.Random, data: bytes) -> bytes:
    buf = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        if not buf:
            break
        op = rng.randrange(6)
        i = rng.randrange(len(buf))
        if op == 0:
            buf[i] ^= 1 << rng.randrange(8)
        elif op == 1:
            del buf[i : i + rng.randint(1, 4)]
        elif op == 2:
            buf[i:i] = rng.randbytes(rng.randint(1, 6))
        elif op == 3:
            buf[i:i] = buf[i : i + rng.randint(1, 20)]  # a repeated stretch
        elif op == 4:
            buf[i:i] = b"\xfa\xfb" + bytes([rng.randrange(256)])
        else:
            del buf[i:]  # truncated
    return bytes(buf)


def feed(rng: random.Random, rx: PacketReceiver, data: bytes, gaps: list[int] | None) -> tuple[list[bytes], int]:
    """Feed ``data`` in random chunks as a reader would see it at 9600 baud: bytes
    arrive back to back, each chunk is read a little late, and the line pauses
    (up to 1.2 s) only at the offsets in ``gaps`` (anywhere if None). Returns the
    payloads and the largest buffer seen."""
    out: list[bytes] = []
    t = last = rng.uniform(0, 100)  # arrival time of the next byte; time of the last feed
    i, most = 0, 0
    stops = sorted(set(gaps or ())) + [len(data)]
    while i < len(data):
        end = min(i + rng.randint(1, 40), next(g for g in stops if g > i))
        t += (end - i) / 960.0
        last = max(last, t + rng.uniform(0, 0.02))
        out += rx.feed(data[i:end], last)
        i = end
        most = max(most, rx.pending)
        if (gaps is None or i in stops) and rng.random() < 0.1:
            t += rng.uniform(0, 1.2)
    out += rx.feed(b"", max(last, t) + 1.0)  # the line falls quiet: what is left expires
    return out, most


def run(streams: int, seed: int) -> int:
    rng = random.Random(seed)
    totals = ReceiverStats()
    nbytes = delivered = laced = laced_frames = laced_lost = forged = mutated = 0
    started = time.perf_counter()
    for k in range(streams):
        frames = real_frames(rng)
        check = plausible_server_frame if rng.random() < 0.75 else None
        rx = PacketReceiver(frame_timeout_s=0.5, check=check)
        if k % 2 == 0:
            # A robot sends a frame's bytes back to back: the line pauses only between parts.
            laced += 1
            parts = [p for f in frames for p in (stray(rng), f)] + [stray(rng)]
            data = b"".join(parts)
            gaps = [sum(map(len, parts[:n])) for n in range(1, len(parts))]
        else:
            mutated += 1
            data, gaps = mutate(rng, b"".join(frames)), None  # a mutated stream may stall mid-frame
        out, most = feed(rng, rx, data, gaps)
        nbytes += len(data)
        delivered += len(out)
        sent = [f[3:-2] for f in frames]
        if most > 202:
            return fail(k, seed, f"buffer held {most} bytes")
        for p in out:
            if not 1 <= len(p) <= MAX_PAYLOAD:
                return fail(k, seed, f"payload of {len(p)} bytes")
            if check is not None and not check(bytearray(frame(p)), len(p) + 2):
                return fail(k, seed, f"implausible payload {p[:8].hex()} delivered")
        if rx.stats.packets != len(out):
            return fail(k, seed, "frame count disagrees with the frames delivered")
        if k % 2 == 0:
            laced_frames += len(sent)
            if all(p in sent for p in out):
                if out != sent:
                    return fail(k, seed, f"lost frames: sent {len(sent)}, got {len(out)}")
            else:
                forged += 1  # the junk matched a 16-bit checksum: a frame no robot sent
                laced_lost += sum(p not in out for p in sent)
        for f in fields(ReceiverStats):
            setattr(totals, f.name, getattr(totals, f.name) + getattr(rx.stats, f.name))
    elapsed = time.perf_counter() - started
    print(f"streams          {streams} ({laced} laced with junk, {mutated} mutated), seed {seed}")
    print(f"bytes            {nbytes}")
    print(f"frames delivered {delivered}")
    print(f"laced: frames sent {laced_frames}, lost 0 outside {forged} streams where junk forged a frame"
          f" ({laced_lost} lost there)")
    for name, value in asdict(totals).items():
        print(f"  {name:<14} {value}")
    print(f"  {'false_headers':<14} {totals.false_headers}")
    print(f"time             {elapsed:.2f} s ({nbytes / elapsed / 1e6:.2f} MB/s, {streams / elapsed:.0f} streams/s)")
    return 0


def fail(k: int, seed: int, why: str) -> int:
    print(f"FAIL stream {k} (seed {seed}): {why}", file=sys.stderr)
    return 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--streams", type=int, default=100_000, help="streams to feed (default 100000)")
    ap.add_argument("--quick", action="store_true", help="a quick run of 3000 streams")
    ap.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    args = ap.parse_args(argv)
    return run(3000 if args.quick else args.streams, args.seed)


if __name__ == "__main__":
    sys.exit(main())
