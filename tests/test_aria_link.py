"""AriaRobotLink against the AmigoBot emulator, over TCP on loopback and over a pty."""

from __future__ import annotations

import math
import socket
import time

import pytest
import serial
from conftest import CEILING_S
from fleetctl_adapters.aria import (
    AMIGO,
    AMIGO_SH,
    AriaRobotLink,
    AriaSettings,
    CommandRefused,
)
from pydantic import ValidationError

from fleetctl import FleetError, LinkError, LinkTimeout, RobotLink
from tests.aria_helpers import (
    QUICK,
    RawClient,
    Robot,
    angle_diff,
    context,
    drive,
    emulator,
    link,
    no_thread_leak,
    wait_until,
)
from tools.amigobot_emulator import TRACK_M

__all__ = ["emulator", "link", "no_thread_leak"]  # fixtures

pytestmark = pytest.mark.usefixtures("no_thread_leak")


def _clip(x: float, lo: float, hi: float) -> float:
    return max(lo, min(hi, x))


# The square is driven the way the runtime drives a fleet: one loop ticks every robot.
# Each robot's plan is a generator that sends its command for this tick and yields.

_TICK_S = 0.02
#: Seconds from a decision to its effect: half the command period plus a SIP period.
_LAG_S = 0.15


def _profile(remaining: float, speed: float, decel: float, lo: float, hi: float) -> float:
    """Speed toward a target ``remaining`` away: a braking curve (most of the robot's
    deceleration) applied to where the robot will be after the link's lag."""
    ahead = remaining - speed * _LAG_S
    return _clip(math.sqrt(max(0.0, 2 * decel * ahead)), lo, hi)


def _tolerances(model) -> tuple[float, float]:
    """Half a position unit (m) and half an angle unit (rad): the SIP's rounding."""
    return model.dist_conv_mm / 2000.0 + 1e-9, math.pi / 4096 + 1e-9


def _check_tracking(emu, lk, model) -> None:
    """The driver's odometry must be one of the poses the emulator put in a SIP, to the unit."""
    x, y, th = lk.status().odometry
    xy_tol, th_tol = _tolerances(model)
    recent = [p for _, p in list(emu.sip_poses)[-30:]]
    assert any(
        abs(x - px) <= xy_tol and abs(y - py) <= xy_tol and abs(angle_diff(th, pth)) <= th_tol for px, py, pth in recent
    ), (model.subclass, (x, y, th), recent[-3:])


def _leg(emu, lk, side: float, model):
    """Straight on odometry, cruising at 0.2 m/s; returns True if a SIP showed both wheels at 0.2 m/s."""
    x0, y0, _ = lk.status().odometry
    tol = model.vel_conv_mm_s / 2000.0 + 1e-9
    at_speed = False
    while True:
        _check_tracking(emu, lk, model)
        st = lk.status()
        left = side - math.hypot(st.odometry[0] - x0, st.odometry[1] - y0)
        if left < 0.003:
            return at_speed
        at_speed |= all(abs(wv - 0.2) <= tol for wv in st.wheel_velocities)
        lk.send(_profile(left, sum(st.wheel_velocities) / 2, 0.8 * QUICK.decel, 0.04, 0.2), 0.0)
        yield


def _turn(emu, lk, heading: float, model):
    while True:
        _check_tracking(emu, lk, model)
        st = lk.status()
        err = angle_diff(heading, st.odometry[2])
        if abs(err) < 0.02:
            return
        w_now = (st.wheel_velocities[1] - st.wheel_velocities[0]) / TRACK_M
        lk.send(0.0, math.copysign(_profile(abs(err), abs(w_now), 0.8 * QUICK.rot_decel, 0.25, 2.5), err))
        yield


def _settle_and_compare(emu, lk, model):
    """Stop; once the robot is at rest and two newer SIPs arrived, odometry must equal
    the true pose within half a position unit and half an angle unit."""
    lk.send(0.0, 0.0)
    while emu.velocity() != (0.0, 0.0):
        yield
    seen = lk.counters.sips
    while lk.counters.sips < seen + 2:
        yield
    x, y, th = lk.status().odometry
    tx, ty, tth = emu.true_pose()
    xy_tol, th_tol = _tolerances(model)
    assert abs(x - tx) <= xy_tol and abs(y - ty) <= xy_tol, (model.subclass, (x, y), (tx, ty))
    assert abs(angle_diff(th, tth)) <= th_tol, (model.subclass, th, tth)


def _square(emu, lk, model, side: float):
    """Four legs and four turns; odometry checked against every SIP on the way and
    against the true pose at rest after each corner."""
    for corner in range(1, 5):
        assert (yield from _leg(emu, lk, side, model)), f"{model.subclass}: never reached 0.2 m/s"
        yield from _turn(emu, lk, corner * math.pi / 2, model)
        yield from _settle_and_compare(emu, lk, model)


def _run_fleet(plans: list, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while plans:
        assert time.monotonic() < deadline, "square not finished in time"
        for plan in list(plans):
            try:
                next(plan)
            except StopIteration:
                plans.remove(plan)
        time.sleep(_TICK_S)


def test_square_over_tcp_and_pty_odometry_follows_the_true_pose(emulator, link):
    robots = []
    for i, (pty, model) in enumerate([(False, AMIGO), (True, AMIGO_SH)]):
        emu = emulator(model.subclass, f"Square{i}", pty=pty, dynamics=QUICK)
        lk = link(emu, settings={"command_rate_hz": 20}, id=f"sq{i}", w_max=2.5)
        robots.append((emu, lk, model))
    assert robots[0][0].url.startswith("socket://127.0.0.1:") and robots[1][0].url.startswith("/dev/")
    for emu, lk, model in robots:
        lk.connect()
        st = lk.status()
        assert st.connected and st.motors_enabled and not st.lost
        assert model.subclass in st.detail and st.odometry == (0.0, 0.0, 0.0)
    _run_fleet([_square(emu, lk, model, side=0.15) for emu, lk, model in robots], timeout=25.0)
    for emu, lk, model in robots:
        x, y, _ = emu.true_pose()
        assert math.hypot(x, y) < 0.04, model.subclass  # back where it started: it was a square
        lk.close()
        assert emu.wait_for(lambda e: not e.is_open and not e.motors_enabled, CEILING_S)
        assert emu.velocity() == (0.0, 0.0)


def test_close_sends_stop_enable_0_and_close_first(emulator, link):
    emu = emulator("amigo", "Safe")
    lk = link(emu)
    lk.connect()
    lk.send(0.2, 0.3)
    assert emu.wait_for(lambda e: e.velocity()[0] > 0.05, CEILING_S)
    t0 = time.monotonic()
    lk.close()
    assert emu.wait_for(lambda e: not e.is_open, CEILING_S)
    after = [(c.name, c.arg) for c in emu.commands(since=t0)]
    assert after[:4] == [("VEL", 0), ("RVEL", 0), ("ENABLE", 0), ("SYNC2/CLOSE", 1)]  # before anything else
    assert emu.wait_for(lambda e: e.velocity() == (0.0, 0.0), CEILING_S)
    assert not lk.status().connected
    lk.close()  # idempotent


def test_stop_commands_zero_at_once_and_estop_sends_e_stop(emulator, link):
    emu = emulator("amigo-sh", "Stopper")
    lk = link(emu)
    lk.connect()
    lk.send(0.3, 0.0)
    assert emu.wait_for(lambda e: e.commanded() == (0.3, 0.0), CEILING_S)
    t0, written = time.monotonic(), lk.link_counters()["bytes_written"]
    lk.stop()
    assert lk.link_counters()["bytes_written"] >= written + 18  # VEL 0 and RVEL 0, written in the call
    assert emu.wait_for(lambda e: e.commanded() == (0.0, 0.0), CEILING_S)
    assert [(c.name, c.arg) for c in emu.commands(since=t0)][:2] == [("VEL", 0), ("RVEL", 0)]
    assert drive(lk, 0.3, 0.0, lambda: emu.velocity()[0] > 0.1, CEILING_S)
    t1, written = time.monotonic(), lk.link_counters()["bytes_written"]
    lk.estop()
    assert lk.link_counters()["bytes_written"] >= written + 6  # E_STOP, written in the call
    assert emu.wait_for(lambda e: any(c.name == "E_STOP" for c in e.commands(since=t1)), CEILING_S)
    assert emu.wait_for(lambda e: e.velocity() == (0.0, 0.0), CEILING_S)
    assert emu.wait_for(lambda e: e.commanded() == (0.0, 0.0), CEILING_S)  # keep-alives re-assert zero


def test_a_command_within_the_limits_is_carried_unchanged_to_the_wire_resolution(emulator, link):
    emu = emulator("amigo", "Limits")  # CONFIGpac TOPs: 500 mm/s, 50 deg/s
    lk = link(emu, v_max=0.3)
    lk.connect()
    for (v, w), wire in [
        ((0.3, math.radians(50)), (0.3, math.radians(50))),  # exactly at both limits
        ((-0.1234, 0.5), (-0.123, math.radians(29))),  # VEL/RVEL round to 1 mm/s and 1 deg/s
        ((0.3004, -math.radians(50.4)), (0.3, -math.radians(50))),  # past a limit by less than that rounding
    ]:
        lk.send(v, w)
        assert emu.wait_for(lambda e, wire=wire: e.commanded() == pytest.approx(wire, abs=1e-9), CEILING_S), (v, w)
    assert lk.counters.refused == 0
    setv = [c.arg for c in emu.commands() if c.name in ("SETV", "SETRV")]
    assert setv == [300, 50]  # the robot is told the same limits


@pytest.mark.parametrize(
    "v, w, limit",
    [(0.6, 0.5, "v_max=0.3000"), (0.0, 5.0, "w_max=0.8727"), (0.301, 0.0, "v_max"), (math.nan, 0.0, "v_max")],
    ids=["over-fleet-v_max", "over-ROTVELTOP", "one-mm/s-over", "nan"],
)
def test_a_command_beyond_the_limits_is_refused_loudly_and_the_robot_stopped(emulator, link, v, w, limit):
    emu = emulator("amigo", "Limits")
    lk = link(emu, v_max=0.3)
    lk.connect()
    lk.send(0.25, 0.2)
    assert emu.wait_for(lambda e: e.velocity()[0] > 0.05, CEILING_S)
    with pytest.raises(CommandRefused) as info:
        lk.send(v, w)
    err = info.value
    assert isinstance(err, LinkError) and isinstance(err, FleetError)  # the loop's send handler catches it
    assert err.robot_id == "a1" and str(err).startswith("a1:") and limit in str(err)
    assert emu.wait_for(lambda e: e.commanded() == (0.0, 0.0), CEILING_S)  # stopped, not driven on
    assert emu.wait_for(lambda e: e.velocity() == (0.0, 0.0), CEILING_S)
    assert lk.counters.refused == 1 and lk.link_counters()["refused"] == 1
    assert "refused=1" in lk.status().detail
    lk.send(0.1, 0.0)  # the next command it can carry goes out as usual
    assert emu.wait_for(lambda e: e.commanded() == pytest.approx((0.1, 0.0), abs=1e-9), CEILING_S)


def test_the_robot_drives_as_the_link_describes_it(emulator, link):
    """What describe() says is what reached the robot: the resolution VEL and RVEL carry,
    and the ramps after the SETA / SETRA the settings sent (before connecting as after)."""
    emu = emulator("amigo-sh", "Ramps")
    lk = link(emu, settings={"trans_accel": 0.5, "trans_decel": 0.9, "rot_accel": 1.2, "rot_decel": 2.0})
    before = lk.describe()
    lk.connect()  # returns once a SIP shows the motors on: the settings' SETA / SETRA went first
    after = lk.describe()
    assert after.motion == emu.core.ramps and before.motion.follow((0, 0), (1, 1), 1) == after.motion.follow(
        (0, 0), (1, 1), 1)
    assert (after.motion.accel, after.motion.decel, after.motion.rot_accel) == (0.5, 0.9, math.radians(69))
    assert after.motion.max_v == 0.75  # the robot said it is an amigo-sh
    dv, dw = after.resolution
    lk.send(0.1234, 0.5)
    wire = (round(0.1234 / dv) * dv, round(0.5 / dw) * dw)
    assert emu.wait_for(lambda e: e.commanded() == pytest.approx(wire, abs=1e-12), CEILING_S)


def test_capabilities_are_declared_and_each_is_a_method():
    assert AriaRobotLink.capabilities == frozenset({"estop"})
    for name in AriaRobotLink.capabilities:
        assert callable(getattr(AriaRobotLink, name))


def test_a_robot_left_open_by_a_crashed_client_is_closed_and_resynced(emulator, link):
    emu = emulator("amigo", "Bridge", close_on_disconnect=False)  # a serial bridge: robot stays OPEN
    raw = RawClient(emu.port)
    raw.send(raw.SYNC0, raw.SYNC1, raw.SYNC2, raw.OPEN, raw.ENABLE1, raw.VEL200)
    assert emu.wait_for(lambda e: e.velocity()[0] > 0.05, CEILING_S)
    raw.close()  # the client dies without CLOSE
    assert emu.wait_for(lambda e: not e.client_connected, CEILING_S)  # the robot saw it go...
    assert emu.is_open  # ...and stays OPEN
    t0 = time.monotonic()
    lk = link(emu)
    lk.connect()
    names = [c.name for c in emu.commands(since=t0)]
    first_close = names.index("SYNC2/CLOSE")
    assert names[first_close + 1 :].count("SYNC1/OPEN") >= 2  # SYNC1 and OPEN came after the CLOSE
    assert emu.core.opens == 2 and emu.core.closes >= 1
    assert lk.status().connected
    assert emu.commanded() == (0.0, 0.0)  # the old setpoint did not survive


def test_unknown_subclass_is_refused_unless_a_model_is_named(emulator, link):
    emu = emulator("amigo-sh", "Odd", subclass="p3dx-sh")
    with pytest.raises(LinkError, match="p3dx-sh") as info:
        link(emu).connect()
    assert info.value.robot_id == "a1"
    lk = link(emu, settings={"model": "amigo-sh"})
    lk.connect()
    assert "amigo-sh" in lk.status().detail and lk.status().connected


def test_nothing_listening_is_a_link_error_from_pyserial(link):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    lk = AriaRobotLink(Robot("a9", f"socket://127.0.0.1:{port}"), {}, context())
    with pytest.raises(LinkError) as info:
        lk.connect()
    assert info.value.robot_id == "a9" and isinstance(info.value.__cause__, serial.SerialException)
    lk.close()


def test_a_silent_robot_times_out_within_the_connect_timeout(link):
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        lk = AriaRobotLink(
            Robot("a8", f"socket://127.0.0.1:{server.getsockname()[1]}"),
            {"connect_timeout_s": 0.8, "sync_timeout_s": 0.2},
            context(),
        )
        with pytest.raises(LinkTimeout):
            lk.connect()
        lk.close()


def test_close_never_raises_when_the_robot_vanished(emulator, link):
    emu = emulator("amigo", "Gone")
    lk = link(emu, settings={"reconnect": False})
    lk.connect()
    lk.send(0.1, 0.0)
    emu.close()
    lk.close()  # the port is dead: stop, ENABLE 0 and CLOSE fail quietly
    assert not lk.status().connected


def test_status_reports_stall_battery_and_enabled_motors(emulator, link):
    emu = emulator("amigo-sh", "Status")
    lk = link(emu)
    assert lk.status() == lk.status() and lk.status().link_age_s == math.inf and not lk.status().connected
    lk.connect()
    emu.stall("left")
    emu.set_battery(10.8)
    assert wait_until(lambda: lk.status().stalled and lk.status().battery_v == pytest.approx(10.8), CEILING_S)
    emu.stall(None)
    assert wait_until(lambda: not lk.status().stalled, CEILING_S)
    st = lk.status()
    assert st.motors_enabled and 0 <= st.link_age_s < 0.5


def test_corrupted_sips_are_dropped_and_counted_and_the_link_stays_up(emulator, link):
    emu = emulator("amigo", "Noisy")
    lk = link(emu, settings={"sip_timeout_s": 1.0})
    lk.connect()
    emu.corrupt(count=4)
    emu.inject(b"\xfa\x00garbage\xfa\xfb")
    assert wait_until(lambda: lk.link_counters()["bad_checksum"] >= 4, CEILING_S)
    counters = lk.link_counters()
    assert lk.status().connected and counters["junk_bytes"] > 0 and counters["resyncs"] >= 1
    assert lk.counters.lost == 0
    # The summary in the status carries the same counts, cumulative.
    detail = dict(kv.split("=") for kv in lk.status().detail.split("; ")[-1].split())
    assert int(detail["bad_checksum"]) >= 4 and int(detail["resyncs"]) >= 1
    assert set(detail) == {"frames", "bad_checksum", "resyncs", "rejected", "timeouts", "refused",
                           "write_errors", "reconnects", "command_timeouts"}


def test_junk_that_forms_a_frame_of_impossible_type_is_rejected_and_counted(emulator, link):
    # FA FB 04 FA FB reads as a valid 2-byte frame when the next SIP's header follows
    # it (the header is its checksum); no robot sends type 0xFA, so it is refused.
    emu = emulator("amigo", "Junk")
    lk = link(emu)
    lk.connect()
    for _ in range(3):
        emu.inject(bytes.fromhex("FAFB04FAFB"))
    assert wait_until(lambda: lk.link_counters()["rejected"] >= 3, CEILING_S)
    assert lk.status().connected and lk.counters.bad_sips == 0 and lk.counters.lost == 0


def test_settings_accept_a_model_or_a_dict_and_forbid_unknown_keys(emulator):
    assert AriaRobotLink.Settings is AriaSettings
    assert AriaSettings.model_config["extra"] == "forbid"
    for name, f in AriaSettings.model_fields.items():
        assert f.description, f"{name} is undocumented"
    with pytest.raises(ValidationError):
        AriaSettings.model_validate({"baudrate": 9600})
    with pytest.raises(ValidationError):
        AriaSettings(keepalive_s=2.5)  # would let the robot's 2 s watchdog trip
    lk = AriaRobotLink(Robot("s1", "loop://"), AriaSettings(baud=19200), context())
    assert lk.settings.baud == 19200 and isinstance(lk, RobotLink)
    lk.close()


def test_registered_as_the_aria_robot_link_and_validated_by_the_core():
    from fleetctl.registry import ROBOT_LINK_GROUP, load_adapter, validate_settings

    cls = load_adapter(ROBOT_LINK_GROUP, "aria")
    assert cls is AriaRobotLink
    settings = validate_settings(cls, {"baud": 9600, "command_rate_hz": 20})
    assert isinstance(settings, AriaSettings) and settings.command_rate_hz == 20

