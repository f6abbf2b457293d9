"""``replay --compare-sim``: an experiment set beside its simulation from the same start."""

from __future__ import annotations

import json

import pytest
import yaml
from click.testing import CliRunner

from fleetctl.audit.compare import PLOTS, compare_sim
from fleetctl.sinks.reading import read_recording
from fleetctl.cli.app import main
from fleetctl.config import parse_fleet
from fleetctl.session.run import run_fleet
from fleetctl.sinks.recorder import Recorder


def _record(lab4_path, path, **sim):
    data = yaml.safe_load(lab4_path.read_text())
    data["sim"].update(sim)
    text = yaml.safe_dump(data)
    fleet = parse_fleet(text)[0]
    run_fleet(fleet, text, dry_run=True, duration_s=15.0, sinks=[Recorder(path)])
    return path


def test_a_dry_run_is_its_own_simulation_to_the_bit(lab4_path, tmp_path):
    """The simulation starts from the recorded first poses with the recorded config: a
    noise-free dry run must come out identical, which pins the alignment of the ticks."""
    c = compare_sim(read_recording(_record(lab4_path, tmp_path / "ideal.mcap")))
    assert c.ticks == 1501 and c.largest_m == 0.0 and c.max_v_diff == 0.0 and c.max_w_diff == 0.0
    assert c.min_distance_exp == c.min_distance_sim


def test_a_noisy_experiment_deviates_and_the_largest_deviation_is_printed(lab4_path, tmp_path):
    path = _record(lab4_path, tmp_path / "noisy.mcap", noise_m=0.002, noise_rad=0.01, latency_s=0.02, seed=3)
    plots = tmp_path / "plots"
    result = CliRunner().invoke(main, ["replay", str(path), "--compare-sim", "--plots", str(plots)])
    assert result.exit_code in (0, 3), result.output
    assert "compared with the simulation from the recording's first measured poses" in result.output
    assert "largest deviation" in result.output
    for name in PLOTS:
        assert (plots / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = json.loads(CliRunner().invoke(main, ["replay", str(path), "--compare-sim", "--json"]).stdout)
    dev = out["compare_sim"]
    # noise and latency move every robot off its twin, by millimetres to centimetres, not metres
    assert 0.001 < dev["largest_m"] < 0.1
    assert all(v > 0 for v in dev["max_deviation_m"].values())
    assert dev["largest_robot"] in ("R1", "R2", "R3", "R4")


class _Wheels:
    """A stand-in simulated link: records what the robot is made to drive."""

    robot_id = "R1"
    capabilities = frozenset({"fleet_links", "estop"})

    def __init__(self):
        self.sent = []

    def send(self, v, w):
        self.sent.append((v, w))


def _aria_description(**settings):
    """What an ARIA link (never connected) says it does, in a 100 Hz fleet."""
    from fleetctl_adapters.aria import AriaRobotLink

    from fleetctl import AdapterContext, SimClock

    class Robot:
        id, link, v_max, w_max = "R1", "socket://127.0.0.1:9", 0.4, 0.8

    class Fleet:
        rate_hz = 100.0

        @staticmethod
        def limit(robot, name):
            return getattr(robot, name)

    return AriaRobotLink(Robot(), settings, AdapterContext(fleet=Fleet(), clock=SimClock())).describe()


def test_the_aria_link_says_what_it_does_to_a_command():
    """aria-protocol.md §3: VEL in whole mm/s, RVEL in whole deg/s; the AmigoBot ramps at
    MobileSim's amigo figures; SETA / SETRA from the settings replace them, capped at the TOPs."""
    import math

    d = _aria_description(command_rate_hz=20)
    assert d.command_rate_hz == 20 and d.resolution == (0.001, math.radians(1))
    assert d.command_timeout_s == 0.15  # three periods of the 20 Hz link (slower than the 100 Hz loop)
    assert (d.motion.accel, d.motion.decel, d.motion.rot_accel, d.motion.rot_decel) == (0.3, 0.75, 0.87, 2.5)
    assert d.changes_commands
    set_ = _aria_description(trans_accel=0.4004, trans_decel=5.0, rot_decel=math.radians(30.2)).motion
    assert (set_.accel, set_.decel, set_.rot_decel) == (0.4, 1.0, math.radians(30))


def test_a_link_that_describes_nothing_special_is_not_wrapped():
    from fleetctl import LinkDescription, SimClock
    from fleetctl.session.modelled import modelled_links

    inner = _Wheels()
    assert not LinkDescription(capacity_hz=5.0, command_timeout_s=0.1).changes_commands
    assert modelled_links({"R1": inner}, {"R1": LinkDescription(command_timeout_s=0.1)}, SimClock())["R1"] is inner


def test_the_aria_link_model_holds_rounds_and_ramps_as_an_amigobot():
    """At 20 setpoints/s a 100 Hz loop's commands are held 5 ticks, carried in whole mm/s
    and deg/s, and reached through the AmigoBot's acceleration ramps."""
    import math

    from fleetctl_adapters.aria.model import AMIGO_DYNAMICS

    from fleetctl import SimClock
    from fleetctl.session.modelled import ModelledLink

    accel, decel = AMIGO_DYNAMICS.accel, AMIGO_DYNAMICS.decel
    clock, inner = SimClock(), _Wheels()
    link = ModelledLink(inner, _aria_description(command_rate_hz=20.0), clock)
    assert link.capabilities == {"estop"}  # the wrapper is no member of the simulated fleet's links
    for _ in range(152):  # 1.52 s at 100 Hz, asking 0.3004 m/s and 0.5 rad/s all along
        link.send(0.3004, 0.5)
        clock.sleep_until(clock.now_ns() + 10_000_000)
    v = [s[0] for s in inner.sent]
    # the ramp: 0.3 m/s² from rest (1 s to 0.3 m/s), never faster; whole mm/s
    assert all(b - a <= accel * 0.01 + 1e-12 for a, b in zip(v, v[1:]))
    assert 0.28 < v[99] < 0.3 and v[-1] == pytest.approx(0.3, abs=1e-15)
    assert inner.sent[-1][1] == pytest.approx(math.radians(29), abs=1e-15)  # 0.5 rad/s is 28.6°/s: 29 whole degrees
    # a new command waits for the next write (every 5 ticks at 20/s), then the robot
    # slows at its deceleration, faster than it sped up
    before = len(inner.sent)
    for _ in range(10):
        link.send(0.0, 0.0)
        clock.sleep_until(clock.now_ns() + 10_000_000)
    slowed = [s[0] for s in inner.sent[before:]]
    held = next(k for k, x in enumerate(slowed) if x < slowed[0])
    assert held == 3  # written at tick 150, the setpoint stands until tick 155
    steps = [a - b for a, b in zip(slowed[held:], slowed[held + 1:])]
    assert steps and all(abs(d - decel * 0.01) < 1e-9 for d in steps)
