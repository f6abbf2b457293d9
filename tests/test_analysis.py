"""The plan against control-law.md's own figures (§5.3, §6): δ_min, the velocity bounds,
β*, the conditions C1–C5, and the bound of a formation that turns with the main leader."""

import math

import numpy as np
import pytest
import yaml

from fleetctl.config import parse_fleet


def _fleet(path, **changes):
    data = yaml.safe_load(path.read_text())
    for key, value in changes.items():
        target = data
        *parents, last = key.split(".")
        for p in parents:
            target = target.setdefault(p, {})
        target[last] = value
    return parse_fleet(yaml.safe_dump(data))[0]


def _conditions(plan):
    return {c.name.split()[0]: c for c in plan.conditions}


def test_sim8_plan_matches_the_documents_figures(sim8_path):
    plan = _fleet(sim8_path).plan()
    assert round(plan.delta_min, 4) == 0.3795  # §6.1 and C1
    top = sorted(plan.bounds.values(), reverse=True)
    assert round(top[0] + top[1], 2) == 14.16  # C2: U_r + U_s
    c = _conditions(plan)
    assert c["C1"].holds and c["C2"].holds and c["C3"].holds
    assert "β* = 0.2081 m" in c["C2"].detail  # §5.3 table
    assert "collinear β* = 0.2042 m" in c["C3"].detail and "one-sided β* = 0.2025 m" in c["C3"].detail
    assert not c["C4"].holds and "0.0305" in c["C4"].detail  # w = 0.1 m is wider than 0.152 d
    assert round(plan.m_dot_max, 3) == 0.247  # ‖ṁ‖ ≤ 0.247 m/s
    assert plan.w_valid


def test_lab4_plan_and_the_documented_reading_of_the_follower_bound(lab4_path):
    plan = _fleet(lab4_path).plan()
    assert round(plan.delta_min, 4) == 0.5333
    U = plan.bounds
    # The code bounds a follower per follower (largest leader bound + √2 k_c over its fewest
    # leader neighbours): U_R1 + U_R2 = 10.82 m/s, β* = 0.2103 m. The document's 12.24 is
    # 2 · max U of the same bounds, which this also reproduces.
    assert round(U["R1"] + U["R2"], 2) == 10.82
    assert round(2 * max(U.values()), 2) == 12.24
    assert "β* = 0.2103 m" in _conditions(plan)["C2"].detail
    assert any("12.24" in note for note in plan.notes)


def _expected_secondary_bound(w_turn: float) -> float:
    """U of a sim8 secondary leader with c = (−1.2, 0), from control-law.md §4.6 by hand:
    U_n + max_t (|ṡ| + s |φ̇|) ‖c‖ + √2 k_f, with U_n = max ‖ṁ‖ + √2 k_m."""
    om = 2 * math.pi / 72
    t = np.linspace(0, 72, 72 * 2000 + 1)
    s, s_dot = 1 + 0.25 * (1 - np.cos(om * t)), 0.25 * om * np.sin(om * t)
    m_dot = 2.0 * om * math.sqrt(2)  # at the crossing point, where ‖ṁ‖ is largest
    return m_dot + math.sqrt(2) * 1.0 + float(np.max(np.abs(s_dot) + s * w_turn)) * 1.2 + math.sqrt(2) * 2.0


def test_a_formation_turning_with_the_main_leader_is_bounded_by_its_turn_rate(sim8_path):
    steady = _fleet(sim8_path).plan().bounds["R6"]
    assert round(steady, 3) == 4.957
    turning = _fleet(sim8_path, **{"formation.rotation": "main_leader_heading", "limits.w_max": 2.0,
                                   "limits.v_max": 0.5}).plan().bounds["R6"]
    assert turning == pytest.approx(_expected_secondary_bound(2.0), abs=2e-3)
    assert turning > steady  # the rotation term is in, not dropped
    still = _fleet(sim8_path, **{"formation.rotation": "none"}).plan().bounds["R6"]
    assert still == pytest.approx(_expected_secondary_bound(0.0), abs=2e-3)


def test_an_unlimited_main_leader_bounds_its_turn_rate_by_its_speed(sim8_path):
    """Without a turn-rate limit, |w_n| ≤ ‖u_n‖ / l with the repulsion of every other robot."""
    plan = _fleet(sim8_path, **{"formation.rotation": "main_leader_heading"}).plan()
    om = 2 * math.pi / 72
    u_n = 2.0 * om * math.sqrt(2) + math.sqrt(2) + math.sqrt(2) * 0.5 * 50 * 7
    assert plan.bounds["R6"] == pytest.approx(_expected_secondary_bound(u_n / 0.15), rel=1e-3)
