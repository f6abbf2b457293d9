"""The benchmark's baselines compute what fleetctl computes (speed is measured there, not here)."""

import numpy as np

from benchmarks.__main__ import ROWS, all_pairs, dense_repulsion, table, tick_cost
from fleetctl.control.law import Repulsion, repulsion


def test_the_all_pairs_repulsion_is_the_laws():
    rng = np.random.default_rng(5)
    field = Repulsion(d=0.2, width=0.1)
    for _ in range(20):
        z = rng.uniform(0, 2, (60, 2))
        active = rng.random(60) > 0.2
        ours, dense = repulsion(z, field, active), dense_repulsion(z, field, active)
        assert np.abs(ours).max() > 0  # some pairs within reach: the comparison bites
        np.testing.assert_allclose(dense, ours, rtol=1e-9, atol=1e-12)


def test_the_all_pairs_tick_commands_what_ours_commands():
    *_, v, w = tick_cost(30, 0.5)
    with all_pairs():
        *_, vb, wb = tick_cost(30, 0.5)
    assert len(v) == len(vb) == 51
    for a, b in zip(v + w, vb + wb):
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12)


def test_the_simulated_worlds_physics_is_measured_within_each_tick():
    _, cpu, physics, _, _ = tick_cost(8, 0.5)
    assert len(physics) == len(cpu) == 50
    assert (physics > 0).all() and (physics < cpu).all()  # timed inside each tick, and only a part of it


def test_the_table_prints_each_figure_beside_its_baseline():
    ROWS.clear()
    from benchmarks.__main__ import row

    row("tick", "N = 8 median", 50.0, 500.0, "µs", "≤ 100 µs", True, "all-pairs tick")
    text = table(ROWS)
    assert "10.0×" in text and "all-pairs tick" in text and "yes" in text
    ROWS.clear()
