"""SIP, SYNC2 and CONFIGpac decoding, unit factors and odometry unwrapping."""

from __future__ import annotations

import math
import struct

import pytest
from fleetctl_adapters.aria import (
    AMIGO,
    AMIGO_SH,
    Dynamics,
    OdometryTracker,
    model_for_subclass,
    parse_config,
    parse_sip,
    parse_sync2,
)
from fleetctl_adapters.aria.odometry import wheel_velocities

from tools.amigobot_emulator import PROFILES, RobotCore

H = bytes.fromhex
DOC_SIP = H(
    "FA FB 21 33 AF 07 00 00 00 04 45 01 45 01 79 00 00 00 04 03 00 00 01 03 DC 05 00 00 00 00 00 79 00 00 C6 93"
)


def sip_payload(x=0, y=0, th=0, lv=0, rv=0, bat=120, stall=0, flags=1, batx10=None) -> bytes:
    p = struct.pack("<BHHhhhBHhHBB", 0x32, x & 0x7FFF, y & 0x7FFF, th, lv, rv, bat, stall, th, flags, 0, 0)
    p += bytes(5)
    if batx10 is not None:
        p += struct.pack("<HB", batx10, 0)
    return p


def test_document_example_sip_decodes_to_its_stated_values():
    sip = parse_sip(DOC_SIP[3:-2])
    x, y, th = OdometryTracker(AMIGO).update(sip)
    assert x == pytest.approx(1.000, abs=0.0003) and y == 0.0  # 1967 units of 0.5083 mm
    assert math.degrees(th) == pytest.approx(90.0)
    assert wheel_velocities(sip, AMIGO) == pytest.approx((0.200, 0.200), abs=1e-4)
    assert sip.battery_dv == 121 and sip.moving
    assert sip.motors_enabled and not (sip.left_stalled or sip.right_stalled)
    assert sip.sonar == ((3, 1500),)


def test_battery_byte_is_used_without_batteryx10_and_batteryx10_wins_with_it():
    assert parse_sip(sip_payload(bat=118)).battery_dv == 118
    assert parse_sip(sip_payload(bat=118, batx10=117)).battery_dv == 117


def test_stall_bits_are_bit_0_left_and_bit_8_right():
    assert parse_sip(sip_payload(stall=0x0001)).left_stalled
    assert parse_sip(sip_payload(stall=0x0100)).right_stalled
    assert not parse_sip(sip_payload(stall=0x00FE)).left_stalled  # bumper bits only


def test_truncated_sips_are_rejected():
    with pytest.raises(ValueError):
        parse_sip(DOC_SIP[3:20])
    with pytest.raises(ValueError):  # claims one sonar reading, carries none
        parse_sip(DOC_SIP[3:3 + 21])


def test_unit_factors_differ_between_amigo_and_amigo_sh():
    p = sip_payload(x=2000, lv=100, rv=100)
    assert OdometryTracker(AMIGO).update(parse_sip(p))[0] == pytest.approx(2000 * 0.5083e-3)
    assert OdometryTracker(AMIGO_SH).update(parse_sip(p))[0] == pytest.approx(2.000)
    assert wheel_velocities(parse_sip(p), AMIGO)[0] == pytest.approx(0.06154)
    assert wheel_velocities(parse_sip(p), AMIGO_SH)[0] == pytest.approx(0.100)


def test_x_unwraps_across_the_15_bit_counter():
    tracker = OdometryTracker(AMIGO_SH)
    for k in range(13):  # 3000 units per SIP, 39000 in all: past 32768
        x, _, _ = tracker.update(parse_sip(sip_payload(x=3000 * k)))
    assert x == pytest.approx(36.000)


def test_small_negative_positions_are_not_read_as_16_m():
    tracker = OdometryTracker(AMIGO)
    x, y, _ = tracker.update(parse_sip(sip_payload(x=-3, y=-1)))  # sent as 0x7FFD, 0x7FFF
    assert x == pytest.approx(-3 * 0.5083e-3) and y == pytest.approx(-0.5083e-3)
    x, _, _ = tracker.update(parse_sip(sip_payload(x=-2000)))
    assert x == pytest.approx(-2000 * 0.5083e-3)


def test_heading_accumulates_through_its_wrap_and_is_reported_wrapped():
    tracker = OdometryTracker(AMIGO_SH)
    for th in (1900, 2040, -2040, -1900):  # crossing +180 deg counter-clockwise
        _, _, theta = tracker.update(parse_sip(sip_payload(th=th)))
    assert theta == pytest.approx(-1900 * 2 * math.pi / 4096)


def test_sync2_strings_and_subclass_lookup():
    reply = H("02 4D 69 6E 69 45 6D 75 00 50 69 6F 6E 65 65 72 00 61 6D 69 67 6F 00")
    ident = parse_sync2(reply)
    assert (ident.name, ident.robot_class, ident.subclass) == ("MiniEmu", "Pioneer", "amigo")
    assert model_for_subclass("AMIGO") is AMIGO
    assert model_for_subclass("amigo-sh-tim5xx") is AMIGO_SH
    assert model_for_subclass("p3dx") is None
    with pytest.raises(ValueError):
        parse_sync2(H("02 41 00 42 00"))


def test_config_packet_fields_in_the_documented_order():
    dyn = Dynamics(max_v=0.5, max_w=math.radians(120), accel=0.3, rot_accel=math.radians(100))
    core = RobotCore(PROFILES["amigo"], "Cfg", (0, 0, 0), dyn, 1.5, None, 12.0)
    payload = core._config_frame()[3:-2]
    cfg = parse_config(payload)
    assert (cfg.robot_type, cfg.subtype, cfg.name) == ("Pioneer", "amigo", "Cfg")
    assert (cfg.trans_vel_top_mm_s, cfg.rot_vel_top_deg_s) == (500, 120)
    # TOP accelerations: the drive's FLASH TOPs (1000 mm/s², 300 deg/s² unless its ramps are steeper)
    assert (cfg.trans_acc_top_mm_s2, cfg.rot_acc_top_deg_s2) == (1000, 300)
    assert cfg.sip_cycle_ms == 100 and cfg.watchdog_ms == 1500
    cut = payload.index(b"Cfg\0") + 5  # through the SIP cycle byte: no WATCHDOG
    assert parse_config(payload[:cut]).watchdog_ms is None
    with pytest.raises(ValueError):
        parse_config(payload[:12])

