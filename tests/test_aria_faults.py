"""The emulator's robot-side behaviour (handshake, watchdog, bad packets) and the
driver's response to faults: a dropped link, a silent radio, reconnection."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from conftest import CEILING_S
from fleetctl_adapters.aria import AriaRobotLink

from tests.aria_helpers import (
    QUICK,
    RawClient,
    Robot,
    context,
    drive,
    emulator,
    link,
    no_thread_leak,
    wait_until,
)
from tools.amigobot_emulator import PROFILES, AmigoBotFleet, RobotCore

__all__ = ["emulator", "link", "no_thread_leak"]  # fixtures

pytestmark = pytest.mark.usefixtures("no_thread_leak")
H = bytes.fromhex


# --- the emulator on its own, spoken to with the document's literal frames ------------


def test_handshake_echoes_and_sends_no_sip_before_open(emulator):
    emu = emulator("amigo", "Hand")
    raw = RawClient(emu.port)
    try:
        raw.send(raw.SYNC0)
        assert raw.recv_for(1.0, expect=6) == H("FA FB 03 00 00 00")
        raw.send(raw.SYNC1)
        assert raw.recv_for(1.0, expect=6) == H("FA FB 03 01 00 01")
        raw.send(raw.SYNC2)
        reply = raw.recv_for(1.0, expect=25)
        assert reply[3:-2] == b"\x02Hand\0Pioneer\0amigo\0"
        assert raw.recv_for(0.25) == b""  # synced but not OPEN: silence
        raw.send(raw.OPEN)
        sips = raw.recv_for(0.35)
        assert sips.count(b"\xfa\xfb") >= 2 and sips[3] == 0x32  # SIPs, motors stopped
    finally:
        raw.close()


def test_out_of_sequence_sync_restarts_the_handshake(emulator):
    emu = emulator("amigo", "Seq")
    raw = RawClient(emu.port)
    try:
        raw.send(raw.SYNC0, raw.SYNC2)  # SYNC1 skipped
        assert raw.recv_for(0.3) == H("FA FB 03 00 00 00")  # and no SYNC2 reply
        raw.send(raw.SYNC1)
        assert raw.recv_for(0.3) == b""  # back at SYNC0
        raw.send(raw.SYNC0, raw.SYNC1)
        assert raw.recv_for(1.0, expect=12) == H("FA FB 03 00 00 00 FA FB 03 01 00 01")
    finally:
        raw.close()


def test_bad_checksum_commands_are_dropped(emulator):
    emu = emulator("amigo", "Drop")
    raw = RawClient(emu.port)
    try:
        raw.send(b"WMS2\r", raw.SYNC0, raw.SYNC1, raw.SYNC2, raw.OPEN, raw.ENABLE1)  # junk first, as ARIA on serial
        assert emu.wait_for(lambda e: e.motors_enabled, CEILING_S)
        bad = bytearray(raw.VEL200)
        bad[-1] ^= 0x01
        raw.send(bytes(bad))
        assert emu.wait_for(lambda e: e.bad_checksums == 1, CEILING_S)
        assert emu.commanded() == (0.0, 0.0)
        raw.send(raw.VEL200)
        assert emu.wait_for(lambda e: e.commanded() == (0.2, 0.0), CEILING_S)
    finally:
        raw.close()


def test_watchdog_at_its_2_s_default_stops_the_drive_and_resumes_on_the_next_command():
    # RobotCore takes time as an argument, so the real 2 s watchdog is checked without waiting.
    core = RobotCore(PROFILES["amigo"], "Dog", (0, 0, 0), PROFILES["amigo"].dynamics, 2.0, None, 12.0)
    for t, frame in enumerate([RawClient.SYNC0, RawClient.SYNC1, RawClient.SYNC2, RawClient.OPEN, RawClient.ENABLE1]):
        core.receive(frame[3:-2], 0.01 * t)
    core.receive(RawClient.VEL200[3:-2], 0.1)
    core.step(2.05)
    assert core.v == pytest.approx(0.2) and not core.watchdog_tripped
    core.step(2.2)  # 2.1 s after VEL: tripped, decelerating at 0.75 m/s²
    assert core.watchdog_tripped and core.v < 0.2
    core.step(3.0)
    x_stopped = core.pose[0]
    assert core.v == 0.0 and core.is_open
    core.step(4.0)
    assert core.pose[0] == x_stopped
    core.receive(RawClient.PULSE[3:-2], 4.0)  # any command: back to the last setpoint
    core.step(5.0)
    assert not core.watchdog_tripped and core.v == pytest.approx(0.2) and core.pose[0] > x_stopped


def test_the_watchdog_stops_a_robot_whose_driver_goes_silent(emulator):
    emu = emulator("amigo", "Silent", watchdog_s=0.5, dynamics=QUICK)
    raw = RawClient(emu.port)
    try:
        raw.send(raw.SYNC0, raw.SYNC1, raw.SYNC2, raw.OPEN, raw.ENABLE1, raw.VEL200)
        assert emu.wait_for(lambda e: e.velocity()[0] == pytest.approx(0.2), CEILING_S)
        assert emu.wait_for(lambda e: e.watchdog_tripped, CEILING_S)  # nothing sent since VEL
        assert emu.wait_for(lambda e: e.velocity() == (0.0, 0.0), CEILING_S)
        x = emu.true_pose()[0]
        sips = emu.sips_sent
        assert emu.wait_for(lambda e: e.sips_sent >= sips + 2, CEILING_S)  # time passes on the robot's own cycle
        assert emu.true_pose()[0] == x and emu.is_open  # stopped, still OPEN
    finally:
        raw.close()


def test_keepalives_hold_the_robot_past_its_watchdog(emulator, link):
    emu = emulator("amigo-sh", "Alive", watchdog_s=0.5)  # CONFIGpac WATCHDOG 500 ms
    lk = link(emu)  # keepalive_s 0.5 by default: the driver tightens it for this robot
    lk.connect()
    t0 = time.monotonic()
    # the loop's same command every tick: the driver writes it as keep-alives only, and six of
    # them span more than twice the watchdog, which none of them let trip
    assert drive(lk, 0.1, 0.0, lambda: emu.watchdog_tripped or sum(c.name == "VEL" for c in emu.commands(since=t0)) >= 6,
                 CEILING_S)
    assert not emu.watchdog_tripped and emu.velocity()[0] == pytest.approx(0.1)


# --- the driver under faults ------------------------------------------------------------


def test_link_lost_when_the_emulator_drops_it_and_back_when_it_returns(emulator, link):
    emu = emulator("amigo", "Flaky")
    lk = link(emu)
    lk.connect()
    lk.send(0.1, 0.0)
    assert emu.wait_for(lambda e: e.velocity()[0] > 0.05, CEILING_S)
    emu.drop_link()
    assert wait_until(lambda: lk.status().lost, CEILING_S)
    st = lk.status()
    assert not st.connected and "lost" in st.detail
    before = st.odometry
    lk.send(0.1, 0.0)  # neither raises while the link is down: the status says lost
    lk.stop()
    assert not wait_until(lambda: lk.status().connected, 0.3)  # a few reconnect attempts get refused
    emu.restore_link()
    assert wait_until(lambda: lk.status().connected, CEILING_S)
    assert not lk.status().lost and lk.counters.reconnects == 1
    assert lk.status().odometry == pytest.approx(before, abs=1e-9)  # continues, not reset to 0
    reconnected = time.monotonic()  # a keep-alive comes, and it is no setpoint of before the loss
    assert emu.wait_for(lambda e: any(c.name == "VEL" for c in e.commands(since=reconnected)), CEILING_S)
    assert emu.commanded() == (0.0, 0.0)  # a reconnect does not resume the old setpoint
    lk.send(0.1, 0.0)
    assert emu.wait_for(lambda e: e.velocity()[0] > 0.05, CEILING_S)


def test_a_silent_radio_is_lost_by_sip_timeout_and_resynced_through_close(emulator, link):
    emu = emulator("amigo-sh", "Radio", close_on_disconnect=False)  # a bridge: the robot stays OPEN
    lk = link(emu)
    lk.connect()
    emu.set_silent(True)
    t0 = time.monotonic()
    assert wait_until(lambda: lk.status().lost, CEILING_S)
    assert time.monotonic() - t0 >= 0.4  # by the 0.5 s SIP timeout, not at once
    assert "no SIP" in lk.status().detail and emu.is_open
    emu.set_silent(False)
    assert wait_until(lambda: lk.status().connected, CEILING_S)
    assert emu.core.opens == 2 and emu.core.closes >= 1  # the still-OPEN robot was CLOSEd first


def test_a_serial_link_that_goes_quiet_is_lost_and_resynced_over_the_pty(emulator, link):
    emu = emulator("amigo", "Serial", pty=True)  # a serial line: the robot never sees a disconnect
    lk = link(emu)
    lk.connect()
    lk.send(0.1, 0.0)
    assert emu.wait_for(lambda e: e.velocity()[0] > 0.05, CEILING_S)
    emu.drop_link()  # on a pty: nothing passes either way
    assert wait_until(lambda: lk.status().lost, CEILING_S)
    st = lk.status()
    assert st.wheel_velocities is None and not st.motors_enabled and st.odometry is not None
    assert emu.is_open  # the robot never heard the CLOSE; its watchdog will stop it
    emu.restore_link()
    assert wait_until(lambda: lk.status().connected, CEILING_S)
    assert emu.core.opens == 2 and emu.core.closes >= 1  # the still-OPEN robot was CLOSEd, then synced
    assert emu.commanded() == (0.0, 0.0)


def test_close_is_bounded_while_a_reconnect_is_in_progress(emulator, link):
    emu = emulator("amigo", "Mute")
    lk = link(emu, settings={"connect_timeout_s": 10.0, "sync_timeout_s": 1.0, "close_timeout_s": 1.0})
    lk.connect()
    emu.set_silent(True)  # lost, then reconnect attempts that get no answer
    assert wait_until(lambda: lk.status().lost, CEILING_S)
    assert emu.wait_for(lambda e: e.connections >= 2, CEILING_S)  # a reconnect's TCP is up: inside its SYNC wait
    t0 = time.monotonic()
    lk.close()
    assert time.monotonic() - t0 < 10.0  # bounded by close_timeout_s, not the reconnect's 10 s connect_timeout_s
    assert not lk.status().connected


def test_delay_fault_holds_every_byte_back(emulator, link):
    emu = emulator("amigo-sh", "Slow")
    lk = link(emu, settings={"sip_timeout_s": 1.0})
    lk.connect()
    emu.set_delay(0.3)
    t0 = time.monotonic()
    lk.stop()
    assert emu.wait_for(lambda e: any(c.name == "RVEL" for c in e.commands(since=t0)), CEILING_S)
    assert emu.commands(since=t0)[0].t - t0 >= 0.3
    assert lk.status().connected  # SIPs still arrive every 100 ms, only late


def test_no_reconnect_when_disabled(emulator, link):
    emu = emulator("amigo", "Once")
    lk = link(emu, settings={"reconnect": False})
    lk.connect()
    emu.drop_link()
    assert wait_until(lambda: lk.status().lost, CEILING_S)
    emu.restore_link()
    # a reconnecting link would be back within its backoff (0.1 s, then at most 0.4 s)
    assert not emu.wait_for(lambda e: e.connections > 1, 1.0)
    assert lk.status().lost and lk.counters.reconnects == 0 and "reconnecting" not in lk.status().detail


def test_a_robot_reset_packet_drops_the_session(emulator, link):
    emu = emulator("amigo", "Reset")
    lk = link(emu)
    lk.connect()
    emu.inject(H("FA FB 03 FF 00 FF"))  # type 0xFF: the microcontroller restarted
    assert wait_until(lambda: lk.counters.lost == 1, CEILING_S)
    assert wait_until(lambda: lk.status().connected, CEILING_S)


# --- fleet and command line -------------------------------------------------------------


def test_fleet_serves_one_robot_per_port_with_true_poses():
    with AmigoBotFleet(3, base_port=0, model="amigo-sh", spacing=0.5) as fleet:
        assert len({r.port for r in fleet}) == 3
        assert [r.true_pose()[0] for r in fleet] == [0.0, 0.5, 1.0]
        links = [AriaRobotLink(Robot(f"r{i}", r.url), {"connect_timeout_s": 3}, context()) for i, r in enumerate(fleet)]
        try:
            for lk in links:
                lk.connect()
            links[1].send(0.1, 0.0)
            assert fleet[1].wait_for(lambda e: e.velocity()[0] > 0.05, CEILING_S)
            assert fleet[0].velocity() == (0.0, 0.0) and fleet[2].velocity() == (0.0, 0.0)
        finally:
            for lk in links:
                lk.close()


def test_command_line_starts_robots_and_takes_fault_commands():
    proc = subprocess.run(
        [sys.executable, "-m", "tools.amigobot_emulator", "--robots", "2", "--base-port", "0", "--model", "amigo-sh"],
        input="pose\nstall 2 left\nbattery 1 10.9\nlog 1\nbogus\nstall\nquit\n",
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("robot 1 Amigo1 amigo-sh socket://127.0.0.1:")
    assert lines[1].startswith("robot 2 Amigo2 amigo-sh socket://127.0.0.1:")
    assert any(line.startswith("Amigo2: pose (0.6, 0.0, 0.0)") for line in lines)
    assert lines.count("ok") == 2 and any("unknown command 'bogus'" in line for line in lines)
    assert any(line.startswith("bad arguments") for line in lines)
