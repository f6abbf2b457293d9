"""An incremental ARIA frame receiver that resynchronises after garbage.

Pure and non-blocking: the caller feeds whatever bytes arrived and gets back the
payloads of the complete, checksum-valid frames among them. Two choices differ
from ARIA's own receiver (both stay wire-compatible, aria-protocol.md §5):

* a byte that fails the ``0xFB`` test is re-tested as a possible ``0xFA``, so a
  stray header byte (``FA FA FB ...``) does not cost the frame after it;
* after a bad checksum, a bad count or a timed-out partial frame, scanning resumes
  at the byte after the failed ``0xFA``, not after the whole claimed frame, so a
  false header that swallowed a real frame gives it back.
"""

from __future__ import annotations

from dataclasses import dataclass

from fleetctl_adapters.aria.packet import HEADER1, HEADER2, MAX_COUNT, MIN_COUNT, checksum


@dataclass
class ReceiverStats:
    """Counters of what the receiver accepted and threw away."""

    packets: int = 0  # valid frames delivered
    bad_checksum: int = 0  # frames dropped for a wrong checksum
    oversize: int = 0  # count byte above MAX_COUNT
    undersize: int = 0  # count byte below MIN_COUNT
    timeouts: int = 0  # partial frames dropped because their bytes stopped coming
    junk_bytes: int = 0  # bytes skipped while hunting for a header


class PacketReceiver:
    """Turns a byte stream into frame payloads (type byte .. last data byte).

    :param frame_timeout_s: a partial frame older than this (s, measured from the
        feed that brought its header) is dropped and the bytes after its header
        rescanned. At 9600 baud a 203-byte frame takes 0.21 s, so keep it above that.
    """

    def __init__(self, frame_timeout_s: float = 0.5) -> None:
        self.frame_timeout_s = frame_timeout_s
        self.stats = ReceiverStats()
        self._buf = bytearray()
        self._pending_since: float | None = None
        self._consumed = 0  # bytes ever removed from the front of the buffer

    @property
    def pending(self) -> int:
        """Bytes held while waiting for the rest of a frame (never more than 203)."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial frame (after flushing the port's input)."""
        self._buf.clear()
        self._pending_since = None

    def feed(self, data: bytes, now: float | None = None) -> list[bytes]:
        """Add ``data``; return the payloads of every frame completed by it, in order.

        ``now`` (s, monotonic) enables the partial-frame timeout; pass it on every
        call, with empty ``data`` too, to let a stale partial frame expire.
        """
        out: list[bytes] = []
        if now is not None and self._stale(now):
            self._expire(out)
        if data:
            front = self._consumed if self._buf else None
            self._buf += data
            self._parse(out)
            if self._buf and self._consumed != front:
                self._pending_since = now  # a new partial frame starts here
        if not self._buf:
            self._pending_since = None
        return out

    def _stale(self, now: float) -> bool:
        since = self._pending_since
        return bool(self._buf) and since is not None and now - since > self.frame_timeout_s

    def _expire(self, out: list[bytes]) -> None:
        # Every buffered byte is equally old, so drain every partial frame,
        # delivering any complete frame a false header was hiding.
        while self._buf:
            self.stats.timeouts += 1
            self._skip(1)
            self._parse(out)
        self._pending_since = None

    def _skip(self, n: int) -> None:
        self.stats.junk_bytes += n
        self._drop(n)

    def _drop(self, n: int) -> None:
        del self._buf[:n]
        self._consumed += n

    def _parse(self, out: list[bytes]) -> None:
        buf = self._buf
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
                    self.stats.oversize += 1
                else:
                    self.stats.undersize += 1
                self._skip(1)
                continue
            if len(buf) < 3 + n:
                return
            payload = bytes(buf[3 : 1 + n])
            if checksum(payload) != (buf[1 + n] << 8) | buf[2 + n]:
                self.stats.bad_checksum += 1
                self._skip(1)
                continue
            self._drop(3 + n)
            self.stats.packets += 1
            out.append(payload)
