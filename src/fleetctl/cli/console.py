"""The operator's console on the run's terminal: one key confirms that the robots whose
link came back may move again, another stops the run (every robot is commanded to stop).

Only a terminal is read, in cbreak mode (keys arrive one by one, Ctrl-C still works), and
restored on the way out, however the run ends; piped or CI standard input is never read.
The keys show on the progress line (:meth:`Console.keys`). A key becomes a command on the
session's operator port; who waits for a confirmation is read from each tick's
``TickRecord.holds``, so the console holds nothing of the loop or its gate.
"""

from __future__ import annotations

import os
import select
import sys
import threading
from typing import Any

import structlog

from fleetctl.operator import By, OperatorPort, OperatorStop
from fleetctl.reasons import Ending
from fleetctl.records import TickRecord
from fleetctl.sinks.base import Sink

log = structlog.get_logger(__name__)

RESUME_KEY, STOP_KEY = "r", "q"
#: How often the reader looks at its stop flag, s (select's timeout).
POLL_S = 0.1


class Console(Sink):
    """Reads keys from ``fd`` (default: standard input, if it is a terminal) on a thread
    of its own while the run goes. Use it as a context manager around the run and hand it
    the session's command port with :meth:`attach` (``run_fleet(on_loop=...)``).

    :param fd: a file descriptor to read (a test passes a pipe); None: stdin when a TTY.
    :param enabled: False: no console at all (a dry run on the simulated clock).
    """

    def __init__(self, fd: int | None = None, enabled: bool = True):
        self.commands: OperatorPort | None = None
        if not enabled:
            fd = None
        elif fd is None:
            fd = sys.stdin.fileno() if _is_tty(sys.stdin) else None
        self.fd = fd
        self._saved: list | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._lost: list[str] = []  # held for a lost link
        self._reconnected: list[str] = []  # of those, the ones whose link answers again

    @property
    def enabled(self) -> bool:
        return self.fd is not None

    # ------------------------------------------------------------------ lifecycle

    def __enter__(self) -> Console:
        if self.fd is not None and os.isatty(self.fd):
            import termios
            import tty

            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)  # keys one by one, no echo; Ctrl-C still a signal
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def attach(self, commands: OperatorPort) -> None:
        """Called with the session's command port before the first tick: start reading keys."""
        self.commands = commands
        if self.fd is not None and self._thread is None:
            self._thread = threading.Thread(target=self._read, name="console", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2 * POLL_S + 1.0)
            self._thread = None
        if self._saved is not None:
            import termios

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None

    # ------------------------------------------------------------------ the sink

    def on_tick(self, rec: TickRecord) -> None:
        lost = rec.holds.waiting_for_operator()
        reconnected = []
        for rid in lost:
            status = rec.link_status.get(rid)
            if status is not None and status.connected and not status.lost:
                reconnected.append(rid)
        with self._lock:
            self._lost, self._reconnected = lost, reconnected

    def on_stop(self, ending: Ending) -> None:
        self._stop.set()

    def keys(self) -> str:
        """What the progress line shows: ``r: resume R2 · q: stop`` (empty without a console)."""
        if not self.enabled:
            return ""
        with self._lock:
            waiting = list(self._reconnected)
        head = f"{RESUME_KEY}: resume {','.join(waiting)} · " if waiting else ""
        return f"{head}{STOP_KEY}: stop"

    # ------------------------------------------------------------------ keys

    def press(self, key: str) -> str | None:
        """Act on one key; what it did (for the log), or None if nothing."""
        if self.commands is None:
            return None
        if key == STOP_KEY:
            self.commands.stop(OperatorStop(By.CONSOLE, f"key {STOP_KEY!r}"))
            return "stop"
        if key == RESUME_KEY:
            with self._lock:
                waiting, lost = list(self._reconnected), list(self._lost)
            for rid in waiting:
                self.commands.resume(rid, By.CONSOLE)
            if waiting:
                return "resume " + ",".join(waiting)
            log.warning("no reconnected robot waits for a confirmation", held=sorted(lost))
        return None

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.fd], [], [], POLL_S)
                if not ready:
                    continue
                data = os.read(self.fd, 64)
            except OSError:
                return
            if not data:  # end of input: the console is gone, the run goes on
                return
            for key in data.decode("utf-8", "replace").lower():
                self.press(key)


def _is_tty(stream: Any) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
