"""A real-time run of robots without speed limits is refused unless forced, like the
preflight's refusal of a lab run (exit 4); a dry run on the simulated clock is not."""

from __future__ import annotations

import pytest
import yaml
from click.testing import CliRunner

from fleetctl.sinks.reading import read_recording
from fleetctl.cli.app import main
from fleetctl.config import load_fleet, parse_fleet
from fleetctl.reasons import EXIT_CONFIG, EXIT_REFUSED
from fleetctl.session.preflight import PreflightRefused, check_limits
from fleetctl.session.run import run_fleet

SIM8_IDS = [f"R{k}" for k in range(1, 9)]


def _run(*args: str):
    return CliRunner().invoke(main, ["run", *args])


@pytest.fixture
def exact(sim8_path, tmp_path):
    """sim8 with exact followers: ``run --agents`` stops at once where run_distributed starts
    (they cannot run as agents), so reaching it costs no process."""
    data = yaml.safe_load(sim8_path.read_text())
    data["followers"] = "exact"
    path = tmp_path / "exact.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_a_realtime_dry_run_without_limits_is_refused_naming_the_robots_and_the_fix(sim8_path, tmp_path):
    record = tmp_path / "refused.mcap"
    result = _run("--fleet", str(sim8_path), "--dry-run", "--realtime", "--duration", "1", "--record", str(record))
    assert result.exit_code == EXIT_REFUSED, result.output
    assert f"no speed or turn-rate limit for {', '.join(SIM8_IDS)}" in result.output
    assert f"fix: fleetctl run --fleet {sim8_path} --dry-run --realtime --limits 0.5 2.0" in result.output
    assert "--force" in result.output
    assert not record.exists()  # nothing ran


def test_forced_it_runs_with_the_refusal_recorded_as_a_warning(sim8_path, tmp_path):
    record = tmp_path / "forced.mcap"
    result = _run("--fleet", str(sim8_path), "--dry-run", "--realtime", "--duration", "0.5", "--force",
                  "--record", str(record))
    assert result.exit_code in (0, 3), result.output  # a half-second run may fail a claim
    forced = [e for e in read_recording(record).events if e["kind"] == "preflight_forced"]
    assert len(forced) == 1 and forced[0]["level"] == "warning"
    assert "no speed or turn-rate limit for R1" in forced[0]["reason"]


@pytest.mark.parametrize("args", [["--realtime", "--limits", "0.5", "2.0"], []], ids=["limits", "simulated-clock"])
def test_with_limits_or_on_the_simulated_clock_it_runs_as_before(sim8_path, tmp_path, args):
    record = tmp_path / "run.mcap"
    result = _run("--fleet", str(sim8_path), "--dry-run", *args, "--duration", "0.5", "--record", str(record))
    assert result.exit_code in (0, 3), result.output
    kinds = [e["kind"] for e in read_recording(record).events]
    assert "preflight_forced" not in kinds and "preflight" not in kinds


def test_agents_in_real_time_without_limits_are_refused_before_any_process_starts(exact):
    result = _run("--fleet", str(exact), "--dry-run", "--agents", "--realtime", "--duration", "1")
    assert result.exit_code == EXIT_REFUSED, result.output
    assert f"fix: fleetctl run --fleet {exact} --dry-run --realtime --agents --limits 0.5 2.0" in result.output
    assert "cannot run as agents" not in result.output  # refused before run_distributed


@pytest.mark.parametrize("args", [[], ["--realtime", "--limits", "0.5", "2.0"], ["--realtime", "--force"]],
                         ids=["lock-step", "limits", "forced"])
def test_agents_in_lock_step_with_limits_or_forced_reach_the_distributed_run(exact, args):
    result = _run("--fleet", str(exact), "--dry-run", "--agents", *args, "--duration", "1")
    assert result.exit_code == EXIT_CONFIG and "cannot run as agents" in result.output, result.output
    assert ("REFUSED" in result.output) == ("--force" in args)  # a forced refusal is said


@pytest.mark.parametrize("realtime", [True, False])
def test_agents_are_told_whether_the_run_is_real_time(sim8_path, monkeypatch, realtime):
    import fleetctl.cli.agents

    calls = []
    monkeypatch.setattr(fleetctl.cli.agents, "run_distributed", lambda *a, **kw: calls.append(kw))
    flags = ["--realtime", "--limits", "0.5", "2.0"] if realtime else []
    result = _run("--fleet", str(sim8_path), "--dry-run", "--agents", *flags, "--no-record")
    assert result.exit_code == 0, result.output
    assert [kw["realtime"] for kw in calls] == [realtime]


def test_only_the_robots_without_limits_are_named(sim8_path):
    data = yaml.safe_load(sim8_path.read_text())
    for robot in data["robots"]:
        if robot["id"] != "R3":
            robot.update(v_max=0.5, w_max=2.0)
    data["robots"][0]["w_max"] = None  # R1 has a speed limit only
    fleet = parse_fleet(yaml.safe_dump(data))[0]
    with pytest.raises(PreflightRefused) as refused:
        check_limits(fleet, force=False)
    assert refused.value.verdict.unlimited == ["R1", "R3"]
    assert check_limits(fleet, force=True).unlimited == ["R1", "R3"]


def test_the_scripting_api_refuses_too_and_a_fleet_with_limits_passes(sim8_path, lab4_path):
    with pytest.raises(PreflightRefused) as refused:
        run_fleet(load_fleet(sim8_path), dry_run=True, realtime=True, duration_s=1.0)
    assert refused.value.verdict.unlimited == SIM8_IDS and not refused.value.verdict.safe
    assert check_limits(load_fleet(lab4_path), force=False) is None
