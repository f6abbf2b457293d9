"""The ARIA link's command timeout, over the AmigoBot emulator: a robot whose sends stop
is stopped by the driver (VEL 0, RVEL 0) long before its own 2 s watchdog would, and the
link counts it. Timing is read from the emulator's own record of what it received."""

from __future__ import annotations

import time

import pytest
from fleetctl_adapters.aria import AriaRobotLink, AriaSettings
from pydantic import ValidationError

from fleetctl import AdapterContext, MonotonicClock
from fleetctl.config import load_fleet, parse_fleet
from fleetctl.errors import ConfigError
from tests.aria_helpers import QUICK, Robot, drive, emulator, link, no_thread_leak

__all__ = ["emulator", "link", "no_thread_leak"]  # fixtures

pytestmark = pytest.mark.usefixtures("no_thread_leak")

TIMEOUT_S = 0.3
WATCHDOG_S = 2.0  # the emulated robot's own


def _first_stop(emu, since: float):
    """The first VEL 0 received after ``since`` and the commands just before and after it."""
    log = emu.commands()
    k = next(k for k, c in enumerate(log) if c.t > since and c.name == "VEL" and c.arg == 0)
    return log[k - 1], log[k], log[k + 1]


@pytest.mark.parametrize("pty", [False, True], ids=["tcp", "pty"])
def test_a_robot_whose_sends_stop_is_stopped_after_the_command_timeout(emulator, link, pty):
    emu = emulator("amigo-sh", "Late", pty=pty, dynamics=QUICK, watchdog_s=WATCHDOG_S)
    lk = link(emu, settings={"command_timeout_s": TIMEOUT_S})
    lk.connect()
    assert drive(lk, 0.2, 0.5, lambda: emu.velocity()[0] > 0.15, 60.0)
    before_last = time.monotonic()  # the emulator stamps with this clock too
    lk.send(0.2, 0.5)  # the last send: the loop goes quiet
    assert emu.wait_for(lambda e: e.velocity() == (0.0, 0.0), 60.0)
    previous, stop, after = _first_stop(emu, before_last)
    assert (after.name, after.arg) == ("RVEL", 0)  # one stop: both halves in one write
    # no earlier than the timeout after the last send, and inside the robot's own watchdog:
    # the command before it was a moving one, less than the watchdog before it
    assert stop.t - before_last >= TIMEOUT_S
    assert previous.name in ("VEL", "RVEL") and previous.arg != 0
    assert stop.t - previous.t < WATCHDOG_S and not emu.watchdog_tripped
    assert lk.counters.command_timeouts == 1
    assert lk.link_counters()["command_timeouts"] == 1 and "command_timeouts=1" in lk.status().detail
    assert drive(lk, 0.0, 0.0, lambda: lk.status().wheel_velocities == (0.0, 0.0), 60.0)  # SIPs say so too
    # the next send drives again; a standstill is never counted
    assert drive(lk, 0.2, 0.0, lambda: emu.velocity()[0] > 0.15, 60.0)
    t_stop = time.monotonic()
    lk.stop()
    # a keep-alive of the standstill, written after the timeout had passed: not counted
    assert emu.wait_for(lambda e: any(c.name == "VEL" and c.t > t_stop + TIMEOUT_S
                                      for c in e.commands(since=t_stop)), 60.0)
    assert lk.counters.command_timeouts == 1


def test_sends_that_keep_coming_are_never_timed_out_even_when_nothing_is_written(emulator, link):
    """The same setpoint every tick is written only as a keep-alive (every 0.67 s here, a
    third of the robot's 2 s watchdog): the timeout counts from the newest send, not from
    the newest write. Only a gap in the sends themselves (a stalled host) may stop it."""
    timeout = 0.5
    emu = emulator("amigo", "Steady", dynamics=QUICK)
    lk = link(emu, settings={"command_timeout_s": timeout})
    lk.connect()
    sends: list[tuple[float, float]] = []  # (start, end) of each send
    clock, t0 = MonotonicClock(), time.monotonic()
    deadline = clock.now_ns()
    for _ in range(400):  # 4 s of a 100 Hz loop, paced as the loop paces itself
        start = time.monotonic()
        lk.send(0.2, 0.0)
        sends.append((start, time.monotonic()))
        deadline += 10_000_000
        clock.sleep_until(deadline)
    gaps = [(a, b) for (a, _), (_, b) in zip(sends, sends[1:]) if b - a > timeout]
    assert lk.counters.command_timeouts <= len(gaps)
    vel = [c for c in emu.commands(since=t0) if c.name == "VEL"]
    assert sum(c.arg == 200 for c in vel) >= 4  # the first write and its keep-alives
    # every zero the robot heard (none, unless the host stalled) came after such a gap began
    assert all(any(a + timeout < c.t for a, _ in gaps) for c in vel if c.arg == 0)


def test_the_default_is_three_periods_of_the_slower_of_the_loop_and_the_link(lab4_path):
    assert AriaSettings().command_timeout(None) == pytest.approx(0.3)  # 10 Hz link, loop unknown
    assert AriaSettings().command_timeout(100.0) == pytest.approx(0.3)
    assert AriaSettings().command_timeout(5.0) == pytest.approx(0.6)
    assert AriaSettings().command_timeout(1.0) == 1.0  # well inside the robot's 2 s watchdog
    assert AriaSettings(command_rate_hz=20).command_timeout(100.0) == pytest.approx(0.15)
    assert AriaSettings(command_timeout_s=0.5).command_timeout(100.0) == 0.5
    fleet = load_fleet(lab4_path)  # 100 Hz loop, 20 Hz link
    lk = AriaRobotLink(Robot("R1", "socket://127.0.0.1:9"), fleet.robot_link.settings,
                       AdapterContext(fleet=fleet, clock=MonotonicClock()))
    assert lk.describe().command_timeout_s == pytest.approx(0.15)
    lk.close()


@pytest.mark.parametrize("value", [0, 2.0, 5])
def test_a_timeout_at_or_past_the_robots_watchdog_is_refused(value, lab4_path):
    with pytest.raises(ValidationError):
        AriaSettings(command_timeout_s=value)
    lines = lab4_path.read_text().splitlines()
    at = next(k for k, line in enumerate(lines) if "command_rate_hz:" in line)
    indent = lines[at][: len(lines[at]) - len(lines[at].lstrip())]
    lines.insert(at + 1, f"{indent}command_timeout_s: {value}")
    with pytest.raises(ConfigError) as err:
        parse_fleet("\n".join(lines), "lab4.yaml")
    (problem,) = err.value.problems
    assert str(problem).startswith(f"lab4.yaml:{at + 2}: robot_link.settings.command_timeout_s: ")
