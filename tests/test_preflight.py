"""Preflight: a real run first simulates the fleet from the measured poses and refuses a
predicted collision; --force runs it anyway, with a recorded warning."""

import json

import pytest
import yaml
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


def _fleetctl(*args):
    import signal
    import subprocess
    import sys

    # the child starts with Ctrl-C's default action, as from a shell, whatever this process does with it
    return subprocess.Popen([sys.executable, "-m", "fleetctl", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def test_ctrl_c_during_the_preflight_means_no_robot_moves(sim8_path):
    import signal

    proc = _fleetctl("run", "--fleet", str(sim8_path), "--limits", "0.5", "2", "--duration", "72", "--no-record")
    try:
        lines = []
        for line in proc.stdout:  # wait for the preflight to start, not for a fixed time
            lines.append(line)
            if line.startswith("preflight: simulating"):
                break
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        proc.kill()
    out = "".join(lines) + out
    assert proc.returncode == 130, out
    assert "stopped before the first tick: operator: SIGINT" in out
    assert "verdict" not in out and "SAFE" not in out  # the preflight was cut: no tick ran


@pytest.mark.parametrize("after_s", [0.3, 0.6, 1.0])
def test_ctrl_c_while_the_command_starts_is_an_operator_stop(sim8_path, after_s):
    """From the first line of the command on, Ctrl-C ends it with 130 and one line, whatever
    is loading (no 'Aborted!', no traceback)."""
    import signal
    import time

    for attempt in range(5):  # a signal before fleetctl's first line is Python's, not ours: later
        proc = _fleetctl("run", "--fleet", str(sim8_path), "--dry-run", "--no-record")
        try:
            time.sleep(after_s + 0.5 * attempt)
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=60)
        finally:
            proc.kill()
        if not (proc.returncode != 130 and "KeyboardInterrupt" in out and "fleetctl/cli" not in out):
            break
    assert proc.returncode == 130, out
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
