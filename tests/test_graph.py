"""control-law.md §2: W = −L_F⁻¹ L_FL is row-stochastic under A1; A1 violations are rejected."""

import numpy as np
import pytest
import yaml

from fleetctl.config import parse_fleet
from fleetctl.control.graph import compile_graph
from fleetctl.errors import ConfigError

SIM8_W = np.array(
    [
        [0.05, 0.15, 0.45, 0.35],
        [0.15, 0.45, 0.35, 0.05],
        [0.45, 0.35, 0.05, 0.15],
        [0.35, 0.05, 0.15, 0.45],
    ]
)


def _fleet(sim8_path, **changes):
    data = yaml.safe_load(sim8_path.read_text())
    data.update(changes)
    return parse_fleet(yaml.safe_dump(data), "test.yaml")[0]


def test_sim8_w_is_the_documented_matrix(sim8_path):
    fleet = _fleet(sim8_path)
    W = fleet.compiled_graph().containment_matrix()
    assert np.allclose(W, SIM8_W, atol=1e-12)


def test_lab4_follower_goes_to_the_centroid(lab4_path):
    fleet = parse_fleet(lab4_path.read_text())[0]
    assert np.allclose(fleet.compiled_graph().containment_matrix(), [[1 / 3, 1 / 3, 1 / 3]], atol=1e-12)


@pytest.mark.parametrize("seed", range(25))
def test_random_valid_graphs_give_row_stochastic_w(sim8_path, seed):
    rng = np.random.default_rng(seed)
    followers, leaders = ["R1", "R2", "R3", "R4"], ["R5", "R6", "R7", "R8"]
    graph = {"R5": {"R8": [-0.6, -0.6]}, "R6": {"R8": [-1.2, 0.0]}, "R7": {"R8": [-0.6, 0.6]}}
    for k, f in enumerate(followers):
        # a path from a leader to each follower: R1 hears a leader, each next one its predecessor
        must = [str(rng.choice(leaders))] if k == 0 else [followers[k - 1]]
        extra = [x for x in followers + leaders if x != f and rng.random() < 0.3]
        graph[f] = {j: float(rng.uniform(0.2, 3.0)) for j in dict.fromkeys(must + extra)}
    W = _fleet(sim8_path, graph=graph).compiled_graph().containment_matrix()
    assert np.all(W >= -1e-12)
    assert np.allclose(W.sum(axis=1), 1.0, atol=1e-12)


def test_removing_the_only_path_from_the_leaders_is_rejected(sim8_path):
    graph = {"R5": {"R8": [-0.6, -0.6]}, "R6": {"R8": [-1.2, 0.0]}, "R7": {"R8": [-0.6, 0.6]},
             "R1": ["R8", "R2"], "R2": ["R1"], "R3": ["R4"], "R4": ["R3"]}
    with pytest.raises(ConfigError) as info:
        _fleet(sim8_path, graph=graph)
    text = str(info.value)
    assert "follower R3 is reached by no leader (assumption A1)" in text
    assert "follower R4 is reached by no leader" in text
    assert "R1" not in text and "R2 is" not in text
    # and the follower Laplacian the code builds for that graph is indeed singular
    fleet = _fleet(sim8_path)
    g = compile_graph(fleet.ids, [r.role for r in fleet.robots], graph)
    lf, _ = g.containment_laplacian()
    assert lf.shape == (4, 4)
    assert np.linalg.matrix_rank(lf) < 4  # R3 and R4 hear only each other: no unique W
    with pytest.raises(np.linalg.LinAlgError):
        g.containment_matrix()
