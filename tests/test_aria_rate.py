"""The link's finite bandwidth: setpoints beyond what 9600 baud carries are replaced,
not queued, and the user is warned once."""

from __future__ import annotations

import time

import pytest
from fleetctl_adapters.aria.ratelimit import (
    SETPOINT_BYTES,
    ByteBudget,
    RateMeter,
    command_budget_bytes_per_s,
)
from structlog.testing import capture_logs

from tests.aria_helpers import emulator, link, no_thread_leak

__all__ = ["emulator", "link", "no_thread_leak"]  # fixtures

pytestmark = pytest.mark.usefixtures("no_thread_leak")

#: 9600 baud = 960 bytes/s; 75 % planned; an amigo's SIP is 30 bytes, 10 per second.
AMIGO_BUDGET = 960 * 0.75 - 300
AMIGO_CAPACITY_HZ = AMIGO_BUDGET / 18  # VEL + RVEL = 2 x 9 bytes


def test_byte_budget_refills_at_its_rate_and_caps_at_its_burst():
    b = ByteBudget(rate=100.0, burst=36, now=0.0)
    assert b.try_take(36, 0.0) and not b.try_take(1, 0.0)
    assert not b.try_take(18, 0.1) and b.try_take(18, 0.18)  # 10 bytes by 0.1 s, 18 by 0.18 s
    b.force_take(18, 0.18)  # a stop goes out even into debt ...
    assert not b.try_take(18, 0.36) and b.try_take(18, 0.54)  # ... and later writes wait for it
    assert command_budget_bytes_per_s(9600, 0.75, 300.0) == pytest.approx(420.0)
    assert RateMeter(1.0).mark(5.0) == 1.0


def _saturate(lk, seconds: float, hz: float = 100.0) -> int:
    """Call send() at ``hz`` with a new setpoint every time; return the number of calls."""
    n = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        lk.send(0.05 + 0.002 * (n % 50), 0.02 * (n % 20))
        n += 1
        time.sleep(1.0 / hz)
    return n


def _events(logs: list[dict], name: str) -> list[dict]:
    return [e for e in logs if e["event"] == name]


def test_100_hz_on_a_9600_baud_link_is_cut_to_what_the_link_carries(emulator, link):
    emu = emulator("amigo", "Rate")
    with capture_logs() as logs:
        lk = link(emu, settings={"command_rate_hz": 100, "baud": 9600})
        lk.connect()
        assert lk.describe().capacity_hz == pytest.approx(AMIGO_CAPACITY_HZ)
        t0 = time.monotonic()
        calls = _saturate(lk, 1.0)
        t1 = time.monotonic()
    window = t1 - t0
    vel = sum(c.name == "VEL" for c in emu.commands(since=t0) if c.t <= t1)
    rx = sum(n for t, n in emu.rx_times if t0 < t <= t1)
    assert calls > 60
    assert rx <= AMIGO_BUDGET * window + 2 * SETPOINT_BYTES  # never more than the budget (plus its burst)
    assert vel <= AMIGO_CAPACITY_HZ * window + 2
    assert vel >= 0.5 * AMIGO_CAPACITY_HZ * window  # and the link is used, not starved
    assert lk.counters.deferred_writes > 0
    warned = _events(logs, "aria.link_saturated")
    assert len(warned) == 1 and warned[0]["log_level"] == "warning"
    assert warned[0]["requested_hz"] == 100 and warned[0]["capacity_hz"] == pytest.approx(AMIGO_CAPACITY_HZ, abs=0.1)


def test_a_loop_faster_than_the_link_is_warned_once_at_the_default_rate(emulator, link):
    emu = emulator("amigo-sh", "Loop")
    with capture_logs() as logs:
        lk = link(emu)  # command_rate_hz 10: within the link
        lk.connect()
        assert _events(logs, "aria.link_saturated") == []
        t0 = time.monotonic()
        _saturate(lk, 1.0)
        t1 = time.monotonic()
    vel = sum(c.name == "VEL" for c in emu.commands(since=t0) if c.t <= t1)
    assert vel <= 10 * (t1 - t0) + 2  # the configured command rate holds
    warned = _events(logs, "aria.link_saturated")
    assert len(warned) == 1 and warned[0]["requested_hz"] > warned[0]["capacity_hz"]


def test_a_fast_link_carries_more(emulator, link):
    emu = emulator("amigo-sh", "Fast")
    with capture_logs() as logs:
        lk = link(emu, settings={"baud": 115200, "command_rate_hz": 50})
        lk.connect()
    # 11520 bytes/s x 0.75 - 33 x 10 for SIPs = 8310 bytes/s = 461 setpoints/s
    assert lk.describe().capacity_hz == pytest.approx((11520 * 0.75 - 330) / 18)
    assert _events(logs, "aria.link_saturated") == []
