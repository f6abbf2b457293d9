"""Laws by name (docs/laws.md): the fleetctl.laws group, the fleet file's ``law`` section,
the containment law as today's, the consensus formation's published claim, and a law's
errors (bad settings, NaN or wrong shapes) named and stopping every robot."""

from __future__ import annotations

import math
import sys
import textwrap

import numpy as np
import pytest
from conftest import CONFIG

from fleetctl.config import load_fleet, parse_fleet
from fleetctl.control.law import Broadcast
from fleetctl.errors import ConfigError, LawError
from fleetctl.registry import LAW_GROUP, available
from fleetctl.session.run import run_fleet
from fleetctl.sinks.base import Sink

CONSENSUS = (CONFIG / "consensus6.yaml").read_text(encoding="utf-8")


def _line_of(text: str, needle: str) -> int:
    return next(k for k, line in enumerate(text.splitlines(), 1) if needle in line)


# ------------------------------------------------------------------ registry and fleet file


def test_the_built_in_laws_are_registered_by_name():
    assert {"containment", "consensus"} <= set(available(LAW_GROUP))


def test_todays_fleet_files_run_the_containment_law(sim8_path):
    fleet = load_fleet(sim8_path)
    assert fleet.law.kind == "containment" and fleet.build_law().name == "containment"


def test_naming_the_containment_law_changes_nothing(sim8_path):
    text = sim8_path.read_text(encoding="utf-8")
    named, _ = parse_fleet(text.replace("graph:\n", "law: {kind: containment}\n\ngraph:\n", 1))
    plain = load_fleet(sim8_path)
    assert named.law.kind == "containment"
    assert named.plan().bounds == plain.plan().bounds
    assert named.law_spec().graph.ids == plain.law_spec().graph.ids


def test_containment_takes_no_law_settings(sim8_path):
    text = sim8_path.read_text(encoding="utf-8").replace("graph:\n", "law: {kind: containment, settings: {k: 1}}\ngraph:\n", 1)
    with pytest.raises(ConfigError) as err:
        parse_fleet(text, "sim8.yaml")
    assert f"sim8.yaml:{_line_of(text, 'law: {kind')}: law.settings" in str(err.value)


def test_containment_still_needs_every_robot_s_role(sim8_path):
    text = sim8_path.read_text(encoding="utf-8").replace("{id: R1, role: follower}", "{id: R1}")
    with pytest.raises(ConfigError) as err:
        parse_fleet(text, "sim8.yaml")
    assert "robots[0].role: Field required" in str(err.value)


def test_an_unknown_law_lists_the_known_ones():
    with pytest.raises(ConfigError) as err:
        parse_fleet(CONSENSUS.replace("kind: consensus", "kind: consensos"), "c.yaml")
    assert "law.kind: no law 'consensos'" in str(err.value) and "consensus, containment" in str(err.value)


@pytest.mark.parametrize("old, new, key, needle", [
    ("    k: 1.0 ", "    k: -1.0 ", "law.settings.k", "    k: -1.0"),
    ("    k: 1.0 ", "    gain: 1.0 ", "law.settings.gain", "    gain: 1.0"),
    ("      R6: [R1, R5, R3]", "      R6: [R1, R5]", "law.settings.neighbours.R6", "      R6: [R1, R5]"),
    ("      R6: [0.3, -0.5196]", "      R7: [0.3, -0.5196]", "law.settings.offsets.R7", "      R7: [0.3"),
])
def test_a_bad_setting_names_the_file_line_law_and_key(old, new, key, needle):
    text = CONSENSUS.replace(old, new)
    with pytest.raises(ConfigError) as err:
        parse_fleet(text, "c.yaml")
    assert f"c.yaml:{_line_of(text, needle)}: {key}: law 'consensus'" in str(err.value)


# ------------------------------------------------------------------ the consensus law


def _consensus():
    fleet, _ = parse_fleet(CONSENSUS)
    return fleet, fleet.build_law()


def test_consensus_step_is_the_documented_formula():
    """ν_i = −k tanh(Σ_j ((z_i − z_j) − (c_i − c_j))) over its neighbours; no push when far apart."""
    fleet, law = _consensus()
    n, c = len(law.ids), law.offsets
    z = 3.0 * c + np.array([0.4, -0.2])  # far apart: the field is off
    out, sent = law.step(0.0, Broadcast.silent(n).heard(z, np.zeros(n)))
    s = fleet.law.settings
    for i, rid in enumerate(law.ids):
        e = sum((z[i] - z[j]) - (c[i] - c[j]) for j in (law.ids.index(r) for r in s["neighbours"][rid]))
        assert np.allclose(out.nominal[i], -s["k"] * np.tanh(e), atol=1e-15)
    assert not out.repulsive.any() and np.array_equal(out.u, out.nominal) and np.array_equal(sent.nu, out.nominal)


def test_consensus_is_at_rest_in_formation_anywhere():
    _, law = _consensus()
    n = len(law.ids)
    out, _ = law.step(0.0, Broadcast.silent(n).heard(law.offsets + np.array([5.0, -2.0]), np.zeros(n)))
    assert np.abs(out.u).max() < 1e-12
    assert np.abs(out.target - (law.offsets + np.array([5.0, -2.0]))).max() < 1e-12


def test_consensus_bound_and_plan():
    fleet, law = _consensus()
    p = fleet.plan()
    assert p.bounds == {rid: pytest.approx(math.sqrt(2.0)) for rid in law.ids}
    assert p.delta_min == pytest.approx(0.6, abs=1e-3) and all(c.holds for c in p.conditions)


def test_check_prints_the_consensus_graph_and_conditions():
    from click.testing import CliRunner

    from fleetctl.cli import main

    result = CliRunner().invoke(main, ["check", "--fleet", str(CONFIG / "consensus6.yaml")])
    assert result.exit_code == 0, result.output
    assert "R1     agent" in result.output and "listens to: R2, R4, R6" in result.output
    assert "[ok] C1 convergence: d + w = 0.3000 m < δ_min = 0.6000 m" in result.output
    assert "[ok] connected graph" in result.output


def test_the_preflight_predicts_only_the_errors_the_law_has():
    from click.testing import CliRunner

    from fleetctl.cli import main

    result = CliRunner().invoke(main, ["check", "--fleet", str(CONFIG / "consensus6.yaml"), "--simulate",
                                       "--duration", "5"])
    assert result.exit_code == 0, result.output
    predicted = next(line for line in result.output.splitlines() if "predicted errors" in line)
    assert "formation" in predicted and "tracking" not in predicted and "containment" not in predicted


def _initial_error(fleet) -> float:
    z = np.array([fleet.sim.initial[rid].front for rid in fleet.ids])
    c = np.array([fleet.law.settings["offsets"][rid] for rid in fleet.ids])
    return float(np.hypot(*((z - z.mean(0)) - (c - c.mean(0))).T).max())


def test_consensus_claim_holds_in_a_dry_run_replay_recompute_and_compare_sim(tmp_path):
    from fleetctl.audit.compare import compare_sim
    from fleetctl.audit.recompute import recompute
    from fleetctl.audit.report import verdict
    from fleetctl.sinks.reading import read_recording
    from fleetctl.sinks.recorder import Recorder

    fleet, _ = parse_fleet(CONSENSUS)
    assert _initial_error(fleet) > 0.5  # the start is far from the formation
    path = tmp_path / "c.mcap"
    result = run_fleet(fleet, CONSENSUS, dry_run=True, duration_s=20.0, sinks=[Recorder(path)])
    v = result.verdict
    assert [c.name for c in v.claims] == ["formation", "safety", "bounded controls"]
    assert v.ok and max(v.formation_max_after.values()) < 1e-3 and v.min_distance >= 0.2
    assert v.to_dict()["tracking_final"] is None  # no main leader: nothing tracked, strict JSON
    rec = read_recording(path)
    again = verdict(rec)
    assert [(c.name, c.holds) for c in again.claims] == [(c.name, c.holds) for c in v.claims]
    assert recompute(rec).identical
    twin = compare_sim(rec)  # a dry run is its own simulation: the twin from its first poses is itself
    assert twin.largest_m < 1e-9 and twin.min_distance_sim == pytest.approx(v.min_distance, abs=1e-9)


def test_consensus_claim_holds_as_agents(fleetctl):
    code, out = fleetctl("run", "--dry-run", "--agents", "--fleet", CONFIG / "consensus6.yaml",
                         "--duration", "16", "--no-record").finish()
    assert code == 0, out
    assert "[ok] formation: every robot's error" in out and "[ok] safety" in out and "verdict: every claim holds" in out


def test_consensus_claim_holds_over_the_fake_lab():
    """NatNet and ARIA on loopback, the lab's limits and 20 Hz setpoints: the claim at a lab's
    tolerance (1 cm, as lab4's claims are in centimetres) and every pair ≥ d. As in lab4, a
    hold (a loaded host's late ticks) excuses the errors of the next ``recovery_s``."""
    import yaml

    from tools.fakelab import FakeLab

    data = yaml.safe_load(CONSENSUS)
    data["limits"] = {"l": 0.15, "v_max": 0.4, "w_max": 0.8}
    data["law"]["settings"].update(k=0.3, tolerance_m=0.01)
    data["claims"] = {"transient_s": 15, "recovery_s": 5}
    for rid, (x, y) in data["law"]["settings"]["offsets"].items():  # a wider hexagon, turned 0.5 rad
        a = math.atan2(y, x) + 0.5
        data["sim"]["initial"][rid] = {"front": [1.5 * math.cos(a), 1.5 * math.sin(a)], "theta": a + 2.0}
    with FakeLab(data, output=lambda *_: None) as lab:
        fleet, _ = parse_fleet(yaml.safe_dump(lab.fleet_data()), "<fake lab>")
        assert _initial_error(fleet) > 0.3
        v = run_fleet(fleet, dry_run=False, duration_s=25.0, handle_signals=False).verdict
    assert v.min_distance >= 0.2
    assert v.ok, v.claims


# ------------------------------------------------------------------ a law that fails


BROKEN = textwrap.dedent('''
    import numpy as np
    from fleetctl.config.laws import Consensus

    class NanLaw(Consensus):
        name = "nan_law"

        def step(self, t, heard, sensed=None, rows=None):
            out, sent = super().step(t, heard, sensed, rows)
            out.u[0] = np.nan
            return out, sent

    class WideLaw(Consensus):
        name = "wide_law"

        def step(self, t, heard, sensed=None, rows=None):
            out, sent = super().step(t, heard, sensed, rows)
            return type(out)(out.reference, out.target, out.nominal, out.repulsive, np.zeros((len(self.ids), 3))), sent
''')


@pytest.fixture
def broken_laws(tmp_path, monkeypatch):
    """Two laws registered in fleetctl.laws the way an installed package registers them."""
    (tmp_path / "broken_laws.py").write_text(BROKEN, encoding="utf-8")
    info = tmp_path / "broken_laws-0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-laws\nVersion: 0\n", encoding="utf-8")
    (info / "entry_points.txt").write_text(
        "[fleetctl.laws]\nnan_law = broken_laws:NanLaw\nwide_law = broken_laws:WideLaw\n", encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    sys.modules.pop("broken_laws", None)


class _Ticks(Sink):
    def __init__(self):
        self.ticks = 0

    def on_tick(self, record) -> None:
        self.ticks += 1


@pytest.mark.parametrize("kind, says", [("nan_law", "non-finite u for R1"), ("wide_law", "u of shape (6, 3)")])
def test_a_failing_law_is_named_and_no_command_is_sent(broken_laws, kind, says):
    fleet, _ = parse_fleet(CONSENSUS.replace("kind: consensus", f"kind: {kind}"))
    ticks = _Ticks()
    with pytest.raises(LawError) as err:
        run_fleet(fleet, dry_run=True, duration_s=1.0, sinks=[ticks])
    assert err.value.law == kind and f"law {kind!r}" in str(err.value) and says in str(err.value)
    assert ticks.ticks == 0  # the failing tick sent nothing, and the run stopped every robot


def test_an_agent_s_unknown_neighbour_is_not_a_law_error():
    """A NaN from a neighbour whose position the row does not know is the gate's to hold."""
    _, law = _consensus()
    n = len(law.ids)
    z = np.full((n, 2), np.nan)
    z[0] = (0.0, 0.0)
    out, _ = law.step(0.0, Broadcast.silent(n).heard(z, np.zeros(n)), rows=[0])
    assert not np.isfinite(out.u[0]).all()
