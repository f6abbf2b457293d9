"""``fleetctl probe`` against the fake lab: what Motive streams, which robot maps to which
body, each link; ``--calibrate`` measures a deliberately offset body within 1 cm and 2°."""

from __future__ import annotations

import math
import re
from pathlib import Path

import yaml
from click.testing import CliRunner

from fleetctl.cli.app import main
from tools.fakelab import FakeLab

ROOT = Path(__file__).resolve().parents[1]
LAB4 = yaml.safe_load((ROOT / "config" / "lab4.yaml").read_text())
NOISY = {"position_noise_m": 0.0005, "heading_noise_rad": 0.003, "network_delay_s": 0.01}


def test_probe_lists_bodies_and_links_without_moving_anything(tmp_path):
    with FakeLab(LAB4) as lab:
        fleet_file = lab.write_fleet(tmp_path / "lab4.yaml")
        before = {rid: robot.true_pose() for rid, robot in lab.robots.items()}
        result = CliRunner().invoke(main, ["probe", "--fleet", str(fleet_file)])
        after = {rid: robot.true_pose() for rid, robot in lab.robots.items()}
    assert result.exit_code == 0, result.output
    assert "Motive" in result.output and "streams 4 rigid bodies: ids [1, 2, 3, 4]" in result.output
    for k in range(1, 5):
        assert f"R{k} -> body 'amigo{k}' (id {k}): tracked" in result.output
        assert re.search(rf"robot R{k}: link \S+ connects: amigo 'Amigo{k}'.*battery \d+\.\d V; motors on",
                         result.output)
    assert before == after  # nothing moved


def test_probe_says_which_body_is_missing_and_which_link_does_not_connect(tmp_path):
    with FakeLab(LAB4) as lab:
        data = lab.fleet_data()
        data["robot_link"]["settings"].update(connect_timeout_s=1.0, sync_attempts=3)
        fleet_file = tmp_path / "lab4.yaml"
        fleet_file.write_text(yaml.safe_dump(data))
        assert lab.command("hide R2 absent") == "ok"
        assert lab.command("drop R3 30") == "ok"
        result = CliRunner().invoke(main, ["probe", "--fleet", str(fleet_file), "--wait", "1"])
    assert result.exit_code == 1, result.output
    assert "R2 -> body 'amigo2'" in result.output and "MISSING" in result.output
    assert "R1 -> body 'amigo1' (id 1): tracked" in result.output
    assert "robot R3: link" in result.output and "does NOT connect" in result.output
    assert "robot R4: link" in result.output and "connects: amigo 'Amigo4'" in result.output


def test_calibrate_measures_an_offset_body_within_1_cm_and_2_degrees(tmp_path):
    offset = (0.03, -0.012, math.radians(6.0))  # pivot 3 cm ahead, 1.2 cm right, heading +6°
    with FakeLab(LAB4, mocap=NOISY, body_offset=offset) as lab:
        fleet_file = lab.write_fleet(tmp_path / "lab4.yaml")
        start = lab.robots["R4"].true_pose()
        result = CliRunner().invoke(main, ["probe", "--fleet", str(fleet_file), "--calibrate",
                                           "--robot", "R1", "--robot", "R4"])
        end = lab.robots["R4"].true_pose()
        untouched = [lab.robots[rid].commanded() for rid in ("R2", "R3")]
    assert result.exit_code == 0, result.output
    found = re.findall(r"(R\d) \(amigo\d\): heading offset ([+-]\d+\.\d)°, pivot offset ([+-]\d+\.\d+) cm "
                       r"forward, ([+-]\d+\.\d+) cm left", result.output)
    assert [f[0] for f in found] == ["R1", "R4"], result.output
    for _, heading, forward, left in found:
        assert abs(float(heading) - 6.0) <= 2.0
        assert abs(float(forward) / 100 - offset[0]) <= 0.01
        assert abs(float(left) / 100 - offset[1]) <= 0.01
    # the fix undoes the offset: pivot back and to the left, body turned the other way
    assert re.search(r"amigo4: .*move the pivot [23]\.\d cm back and [01]\.\d cm left.*rotate the body -[4-8]\.\d°",
                     result.output), result.output
    # it moved a few cm, and the robots not calibrated were never commanded
    moved = math.hypot(end[0] - start[0], end[1] - start[1])
    assert 0.03 < moved < 0.15
    assert untouched == [(0.0, 0.0), (0.0, 0.0)]
