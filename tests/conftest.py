"""Shared fixtures: paths to the shipped fleets and the captured data, a guard that
fails any test leaving a thread running (a leaked link, socket reader or writer), and
fleetctl commands in processes of their own whose output a test waits on line by line."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture
def sim8_path() -> Path:
    return CONFIG / "sim8.yaml"


@pytest.fixture
def lab4_path() -> Path:
    return CONFIG / "lab4.yaml"


@pytest.fixture(autouse=True)
def no_thread_left_running():
    """Fails a test that leaves any thread of its own alive (a link, a socket reader, a writer)."""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 60.0  # a loaded host may take a while to wind a thread down
    while (extra := [t for t in threading.enumerate() if t not in before and t.is_alive()]) \
            and time.monotonic() < deadline:
        extra[0].join(deadline - time.monotonic())
    assert not extra, f"test left threads running: {[t.name for t in extra]}"


#: How long a test waits for what a quiet host does in seconds or less (a start-up, a
#: reply, a robot's response): a ceiling for a slow or loaded host, not an expectation.
CEILING_S = 300.0


def wait_until(predicate, timeout: float = CEILING_S, step: float = 0.01):
    """Poll ``predicate`` until it holds or ``timeout`` s pass; its last value. For what
    nothing signals (a file growing, a socket's state): where an event exists, wait on it."""
    deadline = time.monotonic() + timeout
    while not (value := predicate()) and time.monotonic() < deadline:
        time.sleep(step)
    return value


class Fleetctl:
    """``python -m fleetctl ARGS`` in its own process, stdout and stderr merged; a thread
    reads its lines so a test can wait for what it says instead of for a fixed time."""

    def __init__(self, args, **popen):
        self.proc = subprocess.Popen([sys.executable, "-m", "fleetctl", *map(str, args)], cwd=ROOT,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **popen)
        self.lines: list[str] = []
        self._ended = False
        self._changed = threading.Condition()
        self._reader = threading.Thread(target=self._read, name="fleetctl-output", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._changed:
                self.lines.append(line)
                self._changed.notify_all()
        with self._changed:
            self._ended = True
            self._changed.notify_all()

    @property
    def output(self) -> str:
        with self._changed:
            return "".join(self.lines)

    def wait_line(self, pattern: str, timeout: float = CEILING_S) -> str:
        """The first line matching ``pattern`` (a regular expression); fails if the command
        ends, or ``timeout`` s pass, without one."""
        found = re.compile(pattern).search

        def seen():
            return next((x for x in self.lines if found(x)), None) or self._ended

        with self._changed:
            line = self._changed.wait_for(seen, timeout)
        assert isinstance(line, str), f"no line matching {pattern!r} ({'ended' if line else 'timed out'}):\n{self.output}"
        return line

    def finish(self, timeout: float = CEILING_S) -> tuple[int, str]:
        """Wait for the command to end: (exit status, everything it printed)."""
        code = self.proc.wait(timeout)
        self._reader.join(timeout)
        return code, self.output

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.finish()
        self.proc.stdout.close()


@pytest.fixture
def fleetctl() -> Iterator:
    """Starts ``fleetctl ARGS`` (keyword arguments go to Popen); killed at the end if still running."""
    started: list[Fleetctl] = []

    def start(*args, **popen) -> Fleetctl:
        started.append(Fleetctl(args, **popen))
        return started[-1]

    yield start
    for child in started:
        child.close()
