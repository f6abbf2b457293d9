"""Bad fleet files: one line per problem, naming the file, the line and the key; exit 2."""

import re

import pytest
from click.testing import CliRunner

from fleetctl.cli import main
from fleetctl.config import load_fleet
from fleetctl.errors import ConfigError
from fleetctl.reasons import EXIT_CONFIG


def _edit(sim8_path, tmp_path, old: str, new: str):
    text = sim8_path.read_text()
    assert old in text
    path = tmp_path / "bad.yaml"
    path.write_text(text.replace(old, new, 1))
    return path, text.replace(old, new, 1)


def _line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


CASES = {
    "unknown key": ("rate_hz: 100", "rate_hz: 100\nrate_hzz: 50", "rate_hzz:", "rate_hzz", "Extra inputs are not permitted"),
    "wrong type": ("rate_hz: 100 ", "rate_hz: fast ", "rate_hz: fast", "rate_hz", "valid number"),
    "missing main leader": ("{id: R8, role: main_leader}", "{id: R8, role: leader}", "robots:", "robots", "exactly one robot must be main_leader"),
    "unreachable follower": ("R3: [R6, R5, R4]\n  R4: [R5, R8, R1]", "R3: [R4]\n  R4: [R3]", "R3: [R4]", "graph.R3", "reached by no leader"),
    "negative gain": ("k_c: 3.0", "k_c: -3.0", "gains:", "gains.k_c", "greater than 0"),
    "leader edge without vector": ("R5: {R8: [-0.6, -0.6]}", "R5: [R8]", "R5: [R8]", "graph.R5", "needs a formation vector"),
    "two main leaders": ("{id: R7, role: leader}", "{id: R7, role: main_leader}", "{id: R8, role: main_leader}", "robots[7].role", "found: R7, R8"),
    "shared body": ("{id: R2, role: follower}", "{id: R2, role: follower, body: R1}", "{id: R2, role: follower, body: R1}", "robots[1].body", "share the body"),
    "unknown trajectory kind": ("kind: lemniscate ", "kind: spiral ", "kind: spiral", "trajectory", "lemniscate"),
}


@pytest.mark.parametrize("case", CASES)
def test_bad_config_names_file_line_and_key(sim8_path, tmp_path, case):
    old, new, line_needle, key, message = CASES[case]
    path, text = _edit(sim8_path, tmp_path, old, new)
    with pytest.raises(ConfigError) as info:
        load_fleet(path)
    problems = [p for p in info.value.problems if p.key.startswith(key) and message in p.message]
    assert problems, f"no problem at {key} saying {message!r}: {info.value}"
    assert problems[0].line == _line_of(text, line_needle)

    result = CliRunner().invoke(main, ["check", "--fleet", str(path)])
    assert result.exit_code == EXIT_CONFIG
    lines = result.output.strip().splitlines()
    pattern = re.compile(rf"^error: {re.escape(str(path))}:\d+: \S+: .+$")
    assert lines and all(pattern.match(line) for line in lines), result.output
    assert "Traceback" not in result.output


def test_valid_configs_load(sim8_path, lab4_path):
    assert load_fleet(sim8_path).name == "sim8"
    assert load_fleet(lab4_path).name == "lab4"


def test_missing_file_and_bad_yaml(tmp_path):
    result = CliRunner().invoke(main, ["check", "--fleet", str(tmp_path / "nope.yaml")])
    assert result.exit_code == EXIT_CONFIG and "nope.yaml" in result.output
    bad = tmp_path / "broken.yaml"
    bad.write_text("name: x\nrobots: [\n")
    with pytest.raises(ConfigError) as info:
        load_fleet(bad)
    assert "invalid YAML" in str(info.value) and str(bad) in str(info.value)
