"""``replay --compare-sim``: an experiment set beside its simulation from the same start."""

from __future__ import annotations

import json

import yaml
from click.testing import CliRunner

from fleetctl.audit.compare import PLOTS, compare_sim
from fleetctl.audit.recording import read_recording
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
