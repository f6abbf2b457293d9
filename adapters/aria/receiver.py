"""An incremental ARIA frame receiver that resynchronises after garbage.

Pure and non-blocking: the caller feeds whatever bytes arrived and gets back the
payloads of the complete, checksum-valid frames among them. Where it differs
from ARIA's own receiver it stays wire-compatible (aria-protocol.md §5):

* a byte that fails the ``0xFB`` test is re-tested as a possible ``0xFA``, so a
  stray header byte (``FA FA FB ...``) does not cost the frame after it;
* whenever a header proves false (bad count, bad checksum, an impossible type or
  length, a partial frame that timed out, or one that a complete valid frame
  inside it shows up as false), scanning resumes at the byte after that header's
  ``0xFA``: whatever the false header swallowed is rescanned, never dropped.

A false header is told from a real one as early as the bytes allow: a ``check``
(:func:`~fleetctl_adapters.aria.packet.plausible_server_frame` for robot-to-client
traffic) rejects an impossible type as soon as the type byte is in, and a
complete valid frame found inside a partial one means the partial one is false
(the robot sends a frame's bytes back to back, so a real frame cannot be
overtaken by a later one). Only a false header followed by nothing decisive has
to wait for the timeout.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from fleetctl_adapters.aria.packet import (
    HEADER1,
    HEADER2,
    MAX_COUNT,
    MIN_COUNT,
    checksum,
)

#: ``check(buf, count)``: False if a frame starting like ``buf`` (from its FA, maybe
#: partial) with count byte ``count`` cannot be real.
FrameCheck = Callable[[bytearray, int], bool]


@dataclass
class ReceiverStats:
    """Counters of what the receiver accepted and threw away (cumulative)."""

    packets: int = 0  # valid frames delivered
    bad_checksum: int = 0  # frames dropped for a wrong checksum
    oversize: int = 0  # count byte above MAX_COUNT
    undersize: int = 0  # count byte below MIN_COUNT
    rejected: int = 0  # headers whose type or length the check ruled impossible (checksum-valid or not)
    overtaken: int = 0  # partial frames shown false by a complete valid frame inside them
    timeouts: int = 0  # partial frames dropped because their bytes stopped coming
    junk_bytes: int = 0  # bytes skipped while hunting for a header (false FA bytes included)
    resyncs: int = 0  # times the receiver lost frame alignment and had to hunt for a header

    @property
    def false_headers(self) -> int:
        """Headers that turned out not to start a frame, for whatever reason."""
        return self.bad_checksum + self.oversize + self.undersize + self.rejected + self.overtaken + self.timeouts


class PacketReceiver:
    """Turns a byte stream into frame payloads (type byte .. last data byte).

    :param frame_timeout_s: a partial frame whose header arrived longer ago than
        this (s) is dropped and the bytes after its ``FA`` rescanned. At 9600 baud
        a 203-byte frame takes 0.21 s, so keep it above that.
    :param check: rules out impossible frames early (see :data:`FrameCheck`); None
        accepts any checksum-valid frame, as a receiver of client commands must.
    """

    def __init__(self, frame_timeout_s: float = 0.5, check: FrameCheck | None = None) -> None:
        self.frame_timeout_s = frame_timeout_s
        self.check = check
        self.stats = ReceiverStats()
        self._buf = bytearray()
        self._consumed = 0  # bytes ever removed from the front of the buffer
        # (stream offset of a fed chunk's first byte, its feed time): ages headers.
        self._arrivals: deque[tuple[int, float | None]] = deque()
        self._aligned = True  # False while hunting, so a run of junk is one resync

    @property
    def pending(self) -> int:
        """Bytes held while waiting for the rest of a frame (never more than 202)."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial frame (after flushing the port's input)."""
        self._consumed += len(self._buf)
        self._buf.clear()
        self._arrivals.clear()
        self._aligned = True

    def feed(self, data: bytes, now: float | None = None) -> list[bytes]:
        """Add ``data``; return the payloads of every frame completed by it, in order.

        ``now`` (s, monotonic) enables the partial-frame timeout; pass it on every
        call, with empty ``data`` too, to let a stale partial frame expire. The new
        bytes are parsed before anything expires, so a reader that falls behind
        does not lose frames whose bytes were already waiting.
        """
        out: list[bytes] = []
        if data:
            self._arrivals.append((self._consumed + len(self._buf), now))
            self._buf += data
            self._parse(out)
        if now is not None:
            while self._buf and self._stale(now):
                self.stats.timeouts += 1
                self._skip(1)
                self._parse(out)
        return out

    def _stale(self, now: float) -> bool:
        """True if the partial frame at the front had its header arrive too long ago."""
        front = self._consumed
        arrivals = self._arrivals
        while len(arrivals) > 1 and arrivals[1][0] <= front:
            arrivals.popleft()
        since = arrivals[0][1] if arrivals else None
        return since is not None and now - since > self.frame_timeout_s

    def _skip(self, n: int) -> None:
        self.stats.junk_bytes += n
        if self._aligned:
            self._aligned = False
            self.stats.resyncs += 1
        self._drop(n)

    def _drop(self, n: int) -> None:
        del self._buf[:n]
        self._consumed += n

    def _parse(self, out: list[bytes]) -> None:
        buf = self._buf
        stats = self.stats
        check = self.check
        while buf:
            start = buf.find(HEADER1)
            if start < 0:
                self._skip(len(buf))
                return
            if start:
                self._skip(start)
            if len(buf) < 2:
                return
            if buf[1] != HEADER2:
                self._skip(1)  # buf[1] is re-tested as a first header byte
                continue
            if len(buf) < 3:
                return
            n = buf[2]
            if n > MAX_COUNT or n < MIN_COUNT:
                if n > MAX_COUNT:
                    stats.oversize += 1
                else:
                    stats.undersize += 1
                self._skip(1)
                continue
            if check is not None and not check(buf, n):
                stats.rejected += 1
                self._skip(1)
                continue
            if len(buf) < 3 + n:
                if self._holds_a_frame():
                    stats.overtaken += 1
                    self._skip(1)
                    continue
                return
            payload = bytes(buf[3 : 1 + n])
            if checksum(payload) != (buf[1 + n] << 8) | buf[2 + n]:
                stats.bad_checksum += 1
                self._skip(1)
                continue
            self._drop(3 + n)
            self._aligned = True
            stats.packets += 1
            out.append(payload)

    def _holds_a_frame(self) -> bool:
        """True if a complete, checksum-valid (and plausible) frame starts after the
        header at the front. The front frame is partial, so that frame lies inside
        its claimed bytes, which a real frame's bytes, sent back to back, cannot hold
        except by a 16-bit checksum coincidence."""
        buf = self._buf
        end = len(buf)
        j = buf.find(HEADER1, 1)
        while 0 < j <= end - 3 - MIN_COUNT:
            n = buf[j + 2]
            if (
                buf[j + 1] == HEADER2
                and MIN_COUNT <= n <= MAX_COUNT
                and j + 3 + n <= end
                and checksum(bytes(buf[j + 3 : j + 1 + n])) == (buf[j + 1 + n] << 8) | buf[j + 2 + n]
                and (self.check is None or self.check(buf[j : j + 3 + n], n))
            ):
                return True
            j = buf.find(HEADER1, j + 1)
        return False
