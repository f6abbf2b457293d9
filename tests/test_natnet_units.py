"""Planar mapping, clock sync, frame sequencing and settings of the NatNet source."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import pytest
import yaml
from fleetctl_adapters.natnet import (
    ClockSync,
    FrameSequence,
    NatNetPoseSource,
    NatNetSettings,
    PlanarMapping,
    decode_frame,
    ticks_to_ns,
)
from natnet_helpers import V3, fake_context
from pydantic import ValidationError

from fleetctl import ConfigError


def _about(axis: str, angle: float) -> tuple[float, float, float, float]:
    s, c = math.sin(angle / 2), math.cos(angle / 2)
    return {"x": (s, 0.0, 0.0, c), "y": (0.0, s, 0.0, c), "z": (0.0, 0.0, s, c)}[axis]


# ------------------------------------------------------------------ planar mapping


@pytest.mark.parametrize("alpha", [0.0, 0.3, 1.5, -2.0, 3.0])
def test_y_up_rotation_about_y_gives_that_heading(alpha):
    """natnet.md §3.8 check: a pure rotation α about +Y gives θ = α."""
    x, y, theta = PlanarMapping()((1.0, 0.2, -3.0), _about("y", alpha))
    assert (x, y) == (1.0, 3.0)  # (x, y, z) -> (x, -z)
    assert theta == pytest.approx(alpha, abs=1e-12)


@pytest.mark.parametrize("alpha", [0.0, 0.7, -1.2, 2.9])
def test_z_up_rotation_about_z_gives_that_heading(alpha):
    x, y, theta = PlanarMapping(up_axis="z")((1.0, 2.0, 0.1), _about("z", alpha))
    assert (x, y) == (1.0, 2.0)
    assert theta == pytest.approx(alpha, abs=1e-12)


def test_the_sheets_formulas_on_a_real_tilted_quaternion():
    (rb,) = decode_frame((V3 / "mocapframe_packet_v3.bin").read_bytes(), (3, 0)).rigid_bodies
    qx, qy, qz, qw = rb.orientation
    x, y, theta = PlanarMapping("y")(rb.position, rb.orientation)
    assert (x, y) == (rb.position[0], -rb.position[2])
    assert theta == pytest.approx(math.atan2(2 * (qw * qy - qx * qz), 1 - 2 * (qy ** 2 + qz ** 2)),
                                  abs=1e-6)  # float32 quaternion, slightly non-unit
    _, _, theta_z = PlanarMapping("z")(rb.position, rb.orientation)
    assert theta_z == pytest.approx(math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy ** 2 + qz ** 2)),
                                    abs=1e-6)


@pytest.mark.parametrize("up, forward, expected", [
    ("y", "+x", 0.0), ("y", "-x", math.pi), ("y", "+z", -math.pi / 2), ("y", "-z", math.pi / 2),
    ("z", "+y", math.pi / 2), ("z", "-y", -math.pi / 2), ("z", "-x", math.pi),
])
def test_forward_axis_choice(up, forward, expected):
    theta = PlanarMapping(up, forward)((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))[2]
    assert abs(math.remainder(theta - expected, 2 * math.pi)) < 1e-12


def test_forward_axis_must_be_horizontal():
    with pytest.raises(ValueError):
        PlanarMapping("y", "+y")
    with pytest.raises(ValueError):
        PlanarMapping("z", "-z")


def test_a_body_on_its_nose_has_no_heading():
    assert PlanarMapping()((0.0, 0.0, 0.0), _about("z", math.pi / 2)) is None


# ------------------------------------------------------------------ clock sync

MS = 1_000_000


def test_offset_is_the_least_delayed_sample():
    sync = ClockSync(window_ns=1000 * MS)
    true_offset = -123_456 * MS  # host = server + offset
    for k, delay in enumerate([5, 1, 3, 2, 4]):
        server = k * 8 * MS
        sync.update(server + true_offset + delay * MS, server)
    assert sync.offset_ns == true_offset + 1 * MS
    assert sync.to_host_ns(10 * MS) == 10 * MS + true_offset + MS


def test_window_forgets_old_minima_so_drift_is_followed():
    sync = ClockSync(window_ns=100 * MS)
    sync.update(0, 0)  # offset 0, once
    for t in range(10, 300, 10):  # the clocks drift apart: every later sample is 1 ms higher
        sync.update(t * MS + MS, t * MS)
    assert sync.offset_ns == MS


def test_a_clock_jump_resets_the_estimate():
    sync = ClockSync(window_ns=10_000 * MS, reset_ns=500 * MS)
    sync.update(1000 * MS, 0)
    sync.update(1010 * MS, 10 * MS)
    # Motive restarted: its clock starts again near zero
    assert sync.update(5000 * MS, 3 * MS) == 4997 * MS
    assert sync.resets == 1


def test_window_memory_is_bounded():
    sync = ClockSync(window_ns=10**15, max_samples=50)
    for k in range(1000):
        sync.update(k * MS, -k * MS)  # increasing samples: all kept by a plain window
    assert len(sync._window) <= 50


def test_ticks_to_ns_is_exact():
    assert ticks_to_ns(1416497730518, 3312787) == 1416497730518 * 10**9 // 3312787
    assert ticks_to_ns(3312787, 3312787) == 10**9


# ------------------------------------------------------------------ sequence


def test_sequence_counts_drops_duplicates_and_reorders():
    seq = FrameSequence()
    assert [seq.accept(n, n * 10) for n in (1, 2, 5, 5, 4, 6)] == [True, True, True, False, False, True]
    assert (seq.dropped, seq.duplicates, seq.reordered) == (2, 1, 1)
    assert seq.last_number == 6


def test_sequence_accepts_a_restart_but_never_an_old_frame():
    seq = FrameSequence(restart_gap=100)
    assert seq.accept(5000, 1000)
    assert not seq.accept(10, 500)  # far back and older: a stale frame
    assert seq.accept(10, 2000)  # far back but newer: a new session
    assert (seq.restarts, seq.reordered, seq.last_number) == (1, 1, 10)


# ------------------------------------------------------------------ settings


def test_settings_defaults_and_units():
    s = NatNetSettings()
    assert (s.server, s.command_port, s.up_axis, s.forward_axis, s.multicast) == \
        ("127.0.0.1", 1510, "y", "+x", None)
    for name, field in NatNetSettings.model_fields.items():
        assert field.description, name


@pytest.mark.parametrize("bad", [
    {"servre": "127.0.0.1"},
    {"server": "motive.local"},
    {"multicast_group": "10.0.0.1"},
    {"command_port": 70000},
    {"natnet_version": "5.0"},
    {"natnet_version": "three"},
    {"up_axis": "z", "forward_axis": "+z"},
    {"handshake": False},
    {"handshake": False, "natnet_version": "3.0"},
    {"handshake": False, "natnet_version": "2.9", "multicast": False},
    {"stale_timeout_s": 0},
])
def test_settings_reject(bad):
    with pytest.raises(ValidationError):
        NatNetSettings.model_validate(bad)


def test_source_accepts_a_dict_or_a_settings_instance():
    ctx = fake_context("amigo1")
    assert NatNetPoseSource({"server": "127.0.0.1", "up_axis": "z"}, ctx).settings.up_axis == "z"
    settings = NatNetSettings(forward_axis="-x")
    assert NatNetPoseSource(settings, ctx).settings is settings
    with pytest.raises(ValidationError):
        NatNetPoseSource({"bogus": 1}, ctx)


def test_fleet_file_errors_in_natnet_settings_name_key_and_line():
    from fleetctl.config import parse_fleet

    lab4 = Path(__file__).resolve().parents[1] / "config" / "lab4.yaml"
    data = yaml.safe_load(lab4.read_text())
    data["pose_source"] = {"kind": "natnet", "settings": {"server": "127.0.0.1", "up_axs": "y"}}
    text = yaml.safe_dump(data, sort_keys=False)
    with pytest.raises(ConfigError) as err:
        parse_fleet(text, "lab.yaml")
    problem = next(p for p in err.value.problems if "up_axs" in p.key)
    assert problem.key == "pose_source.settings.up_axs" and problem.line is not None
    data["pose_source"]["settings"] = {"server": "127.0.0.1", "up_axis": "z", "forward_axis": "+y"}
    fleet, _ = parse_fleet(yaml.safe_dump(data, sort_keys=False), "lab.yaml")
    assert fleet.pose_source.kind == "natnet"


def test_latest_before_start_is_the_empty_frame():
    from fleetctl import EMPTY_FRAME

    src = NatNetPoseSource({}, fake_context("amigo1"))
    assert src.latest() is EMPTY_FRAME
    assert src.status()["stale"] is True
    src.close()


def test_untracked_real_2_10_body_is_not_valid():
    """The real 2.10 frame's body is untracked yet carries a pose: it must not be used."""
    data = (V3.parents[1] / "python_natnet_dev/test_data/mocapframe_packet_v2.bin").read_bytes()
    frame = decode_frame(data, (2, 10))
    assert not frame.rigid_bodies[0].tracking_valid and any(frame.rigid_bodies[0].position)
    src = NatNetPoseSource({}, fake_context("1"))
    src._resolve()
    src._on_frame(frame, 10**12)
    pose = src.latest().bodies["1"]
    assert pose.valid is False and math.isnan(pose.x)
    src.close()


def test_struct_sizes_match_the_tables():
    from fleetctl_adapters.natnet.layout import RIGID_BODY, layout_for

    assert RIGID_BODY.size == 38
    assert layout_for((3, 0)).suffix.size == 46  # timecode..end tag, §3.6
    assert layout_for((4, 1)).suffix.size == 54
    assert layout_for((3, 0)).lm_struct.size == 26 and layout_for((2, 6)).lm_struct.size == 22
    assert struct.calcsize("<i3ff") == 20 == layout_for((2, 5)).lm_struct.size
