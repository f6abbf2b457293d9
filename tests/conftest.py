"""Shared fixtures: paths to the shipped fleets and the captured data, and a guard that
fails any test leaving a thread running (a leaked link, socket reader or writer)."""

from __future__ import annotations

import threading
import time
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
    deadline = time.monotonic() + 2.0
    while extra := [t for t in threading.enumerate() if t not in before and t.is_alive()]:
        if time.monotonic() > deadline:
            break
        time.sleep(0.01)
    assert not extra, f"test left threads running: {[t.name for t in extra]}"
