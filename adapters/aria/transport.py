"""The byte pipe to one robot, opened with pyserial's ``serial_for_url``.

``/dev/ttyUSB0``, a pty path or ``socket://host:8101`` all go through the same
calls; nothing here looks at the URL. pyserial's exceptions become
:class:`fleetctl.LinkError` / :class:`fleetctl.LinkTimeout` at this edge.
"""

from __future__ import annotations

import threading

import serial
import structlog

from fleetctl import LinkError, LinkTimeout

log = structlog.get_logger(__name__)

#: Longest a read blocks, s: the I/O thread's reaction time to close() and its write tick.
READ_TIMEOUT_S = 0.02
#: Most bytes taken in one read_some(): bounds a burst's processing time.
READ_CHUNK_MAX = 4096


class Port:
    """An open link to one robot. Writes are serialised; close() never raises."""

    def __init__(self, url: str, baud: int, robot_id: str, write_timeout_s: float) -> None:
        self.url = url
        self.robot_id = robot_id
        self._write_lock = threading.Lock()
        try:
            self._ser = serial.serial_for_url(
                url, baudrate=baud, timeout=READ_TIMEOUT_S, write_timeout=write_timeout_s
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"cannot open {url}: {exc}", robot_id) from exc
        self.bytes_written = 0
        self.bytes_read = 0

    def write(self, data: bytes) -> None:
        """Write ``data`` whole; raises LinkTimeout if the link does not take it in time."""
        with self._write_lock:
            try:
                self._ser.write(data)
            except serial.SerialTimeoutException as exc:
                raise LinkTimeout(f"write to {self.url} timed out", self.robot_id) from exc
            except (serial.SerialException, OSError, AttributeError, TypeError) as exc:
                # AttributeError/TypeError: pyserial after a concurrent close.
                raise LinkError(f"write to {self.url} failed: {exc}", self.robot_id) from exc
            self.bytes_written += len(data)

    def read_some(self) -> bytes:
        """Whatever has arrived, waiting at most READ_TIMEOUT_S for the first byte."""
        try:
            data = self._ser.read(1)
            while data and len(data) < READ_CHUNK_MAX:
                waiting = self._ser.in_waiting
                if not waiting:
                    break
                data += self._ser.read(min(waiting, READ_CHUNK_MAX - len(data)))
        except (serial.SerialException, OSError, AttributeError, TypeError) as exc:
            raise LinkError(f"read from {self.url} failed: {exc}", self.robot_id) from exc
        self.bytes_read += len(data)
        return data

    def flush_input(self) -> None:
        """Discard what the OS holds for us."""
        try:
            self._ser.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"flush of {self.url} failed: {exc}", self.robot_id) from exc

    def drain(self) -> None:
        """Wait until written bytes have left (serial ports; a no-op on sockets)."""
        try:
            self._ser.flush()
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"drain of {self.url} failed: {exc}", self.robot_id) from exc

    @property
    def baud(self) -> int:
        return int(self._ser.baudrate)

    @baud.setter
    def baud(self, value: int) -> None:
        try:
            self._ser.baudrate = value
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"cannot set {self.url} to {value} baud: {exc}", self.robot_id) from exc

    def close(self) -> None:
        """Release the port; never raises."""
        with self._write_lock:
            try:
                self._ser.close()
            except Exception as exc:  # close must not fail the caller's cleanup
                log.warning("aria.port_close_failed", robot=self.robot_id, url=self.url, error=str(exc))
