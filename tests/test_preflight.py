"""Preflight: a real run first simulates the fleet from the measured poses and refuses a
predicted collision; --force runs it anyway, with a recorded warning."""

import json
import signal
from pathlib import Path

import pytest
import yaml
from conftest import CEILING_S, wait_until
from click.testing import CliRunner
from mcap.reader import make_reader

from fleetctl.cli import main
from fleetctl.config import parse_fleet
from fleetctl.reasons import EXIT_REFUSED
from fleetctl.session.preflight import simulate

COLLIDING = {
    "name": "collide2",
    "rate_hz": 50,
    "duration_s": 6,
    "robots": [{"id": "R1", "role": "follower"}, {"id": "R2", "role": "main_leader"}],
    # a follower whose only neighbour is the main leader converges onto it
    "graph": {"R1": ["R2"]},
    "trajectory": {"kind": "line", "start": [0.0, 0.0], "direction": [1.0, 0.0], "speed": 0.1},
    "gains": {"k_m": 1.0, "k_f": 2.0, "k_c": 3.0},
    "avoidance": {"enabled": False},
    "sim": {"initial": {"R1": {"front": [1.0, 0.5], "theta": 3.1}, "R2": {"front": [0.0, 0.0], "theta": 0.0}}},
}


@pytest.fixture
def colliding(tmp_path):
    path = tmp_path / "collide2.yaml"
    path.write_text(yaml.safe_dump(COLLIDING))
    return path


def test_simulation_predicts_the_collision(colliding):
    verdict = simulate(parse_fleet(colliding.read_text())[0])
    assert not verdict.safe
    assert any("collision predicted: R1–R2" in f for f in verdict.findings)
    assert verdict.verdict.min_distance < 0.2


def test_safe_fleet_passes(lab4_path):
    verdict = simulate(parse_fleet(lab4_path.read_text())[0], duration_s=10)
    assert verdict.safe and verdict.findings == []


def test_the_preflight_drives_the_robots_as_their_links_describe_themselves(lab4_path):
    """A lab fleet's ARIA links say they write 20 setpoints/s in whole mm/s and deg/s to
    robots that ramp; simulated links say nothing of the kind. Robots that reach each
    command late saturate longer than ideal ones following the same law."""
    from fleetctl.session.adapters import describe_links

    lab = parse_fleet(lab4_path.read_text())[0]
    ideal = lab.model_copy(update={"robot_link": lab.robot_link.model_copy(update={"kind": "sim", "settings": {}})})
    said = describe_links(lab)
    assert sorted(said) == ["R1", "R2", "R3", "R4"]
    assert all(d.command_rate_hz == 20 and d.motion is not None and d.changes_commands for d in said.values())
    assert all(not d.changes_commands and d.command_timeout_s == 0.03 for d in describe_links(ideal).values())
    ramped, exact = simulate(lab, duration_s=5).verdict, simulate(ideal, duration_s=5).verdict
    assert all(ramped.saturated_longest_s[r] >= exact.saturated_longest_s[r] for r in said)
    assert ramped.saturated_longest_s["R1"] > exact.saturated_longest_s["R1"] + 0.5


def test_check_simulate_reports_unsafe(colliding):
    result = CliRunner().invoke(main, ["check", "--fleet", str(colliding), "--simulate"])
    assert result.exit_code == EXIT_REFUSED
    assert "REFUSED" in result.output and "collision predicted" in result.output


def test_run_refuses_then_force_runs_with_a_recorded_warning(colliding, tmp_path):
    record = tmp_path / "forced.mcap"
    refused = CliRunner().invoke(main, ["run", "--fleet", str(colliding), "--duration", "1", "--no-record"])
    assert refused.exit_code == EXIT_REFUSED, refused.output
    assert "collision predicted" in refused.output and "--force" in refused.output

    forced = CliRunner().invoke(
        main, ["run", "--fleet", str(colliding), "--duration", "1", "--force", "--record", str(record)]
    )
    assert forced.exit_code in (0, 3), forced.output
    with record.open("rb") as f:
        events = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/fleet/events"]
    forced_events = [e for e in events if e["kind"] == "preflight_forced"]
    assert forced_events and forced_events[0]["level"] == "warning"
    assert "collision predicted" in forced_events[0]["reason"]


def _fleetctl(fleetctl, *args):
    # the child starts with Ctrl-C's default action, as from a shell, whatever this process does with it
    return fleetctl(*args, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def test_ctrl_c_during_the_preflight_means_no_robot_moves(sim8_path, fleetctl):
    run = _fleetctl(fleetctl, "run", "--fleet", sim8_path, "--limits", "0.5", "2", "--duration", "72", "--no-record")
    run.wait_line("^preflight: simulating")  # the preflight started
    run.proc.send_signal(signal.SIGINT)
    code, out = run.finish()
    assert code == 130, out
    assert "stopped before the first tick: operator: SIGINT" in out
    assert "verdict" not in out and "SAFE" not in out  # the preflight was cut: no tick ran


def _catches(pid: int, sig: signal.Signals) -> bool:
    """Whether a process has a handler of its own for ``sig`` (its SigCgt mask in /proc)."""
    status = Path(f"/proc/{pid}/status").read_text()
    mask = next(line.split()[1] for line in status.splitlines() if line.startswith("SigCgt:"))
    return bool(int(mask, 16) >> (sig - 1) & 1)


@pytest.mark.parametrize("when", ["importing", "running"])
def test_ctrl_c_while_the_command_starts_is_an_operator_stop(sim8_path, fleetctl, when):
    """From the first line of the command on, Ctrl-C ends it with 130 and one line, whatever
    is loading (no 'Aborted!', no traceback): at once, and once the run goes."""
    run = _fleetctl(fleetctl, "run", "--fleet", sim8_path, "--dry-run", "--no-record", "--duration", 600)
    # its first line takes SIGINT, then SIGTERM; before it, Ctrl-C is Python's own
    assert wait_until(lambda: _catches(run.proc.pid, signal.SIGTERM), CEILING_S), run.output
    if when == "running":
        run.wait_line("^t = ")
    run.proc.send_signal(signal.SIGINT)
    code, out = run.finish()
    assert code == 130, out
    assert "Traceback" not in out and "Aborted" not in out
    assert "stopped by the operator" in out or "operator: SIGINT" in out


def test_check_simulate_and_run_agree_on_a_lab_fleet(lab4_path, tmp_path):
    """A fleet on lab adapters without limits: check --simulate refuses it as run would."""
    data = yaml.safe_load(lab4_path.read_text())
    data["limits"].update(v_max=None, w_max=None)
    path = tmp_path / "unlimited.yaml"
    path.write_text(yaml.safe_dump(data))
    result = CliRunner().invoke(main, ["check", "--fleet", str(path), "--simulate", "--duration", "5"])
    assert result.exit_code == EXIT_REFUSED and "no speed or turn-rate limit" in result.output
    result = CliRunner().invoke(main, ["check", "--fleet", str(lab4_path), "--simulate", "--duration", "5"])
    assert result.exit_code == 0 and "SAFE for the lab" in result.output


def test_a_body_that_never_arrives_is_named_with_what_did_arrive(lab4_path, tmp_path):
    """The start-up failure says which robot has no pose and what the mocap sent instead."""
    from tools.fakelab import FakeLab

    with FakeLab(yaml.safe_load(lab4_path.read_text())) as lab:
        assert lab.command("hide R2") == "ok"
        path = lab.write_fleet(tmp_path / "lab4.yaml")
        result = CliRunner().invoke(main, ["run", "--fleet", str(path), "--no-record", "--duration", "1"])
    assert result.exit_code == 1
    assert "no tracked pose within 5 s for R2" in result.output
    assert "'amigo2' (id 2) is streamed but never tracked" in result.output
