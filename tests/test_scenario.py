"""``fleetctl scenario``: fleet files of any size that check and dry-run accept."""

import numpy as np
import pytest
from click.testing import CliRunner

from fleetctl.cli import main
from fleetctl.config import parse_fleet
from fleetctl.config.scenarios import scenario_data, scenario_text
from fleetctl.control.geometry import inside_hull, pairwise_distances


@pytest.mark.parametrize("kind,n", [("ring", 4), ("ring", 8), ("ring", 37), ("grid", 9), ("grid", 50),
                                    ("ring", 1000), ("grid", 1000)])
def test_a_scenario_is_a_valid_fleet_of_n_robots_with_safe_start_poses(kind, n):
    fleet = parse_fleet(scenario_text(kind, n))[0]
    assert len(fleet.robots) == n and len({r.id for r in fleet.robots}) == n
    roles = [r.role.value for r in fleet.robots]
    assert roles.count("main_leader") == 1 and "follower" in roles
    fronts = np.array([fleet.sim.initial[r.id].front for r in fleet.robots])
    assert pairwise_distances(fronts).min() >= 0.5 - 1e-9  # no two start within the field's reach
    leaders = fronts[[r != "follower" for r in roles]]
    followers = fronts[[r == "follower" for r in roles]]
    assert inside_hull(followers, leaders).all()  # followers start inside
    W = fleet.compiled_graph().containment_matrix()  # raises if a follower reaches no leader
    assert np.all(W >= -1e-12) and np.allclose(W.sum(axis=1), 1.0)


def test_the_file_is_commented_and_spacing_is_kept():
    text = scenario_text("grid", 30, spacing=0.8)
    assert text.startswith("# grid30: 30 robots") and "# followers: the neighbours they listen to" in text
    data = scenario_data("grid", 30, spacing=0.8)
    fronts = np.array([p["front"] for p in data["sim"]["initial"].values()])
    assert pairwise_distances(fronts).min() == pytest.approx(0.8)


def test_sizes_a_layout_cannot_hold_are_refused():
    with pytest.raises(ValueError, match="at least 9"):
        scenario_text("grid", 8)
    with pytest.raises(ValueError, match="spacing"):
        scenario_text("ring", 20, spacing=0.3)


def test_the_command_writes_a_file_check_and_a_dry_run_accept(tmp_path):
    runner = CliRunner()
    path = tmp_path / "ring12.yaml"
    out = runner.invoke(main, ["scenario", "ring", "--robots", "12", "-o", str(path)])
    assert out.exit_code == 0, out.output
    checked = runner.invoke(main, ["check", "--fleet", str(path)])
    assert checked.exit_code == 0, checked.output
    assert "fleet ring12: 12 robots" in checked.output
    ran = runner.invoke(main, ["run", "--fleet", str(path), "--dry-run", "--no-record", "--duration", "3"])
    assert ran.exit_code == 0, ran.output
    assert "safety: minimum front-point distance" in ran.output and "[ok] safety" in ran.output


def test_the_command_prints_to_stdout_and_refuses_bad_sizes():
    runner = CliRunner()
    out = runner.invoke(main, ["scenario", "grid", "--robots", "16"])
    assert out.exit_code == 0 and parse_fleet(out.output)[0].name == "grid16"
    bad = runner.invoke(main, ["scenario", "grid", "--robots", "5"])
    assert bad.exit_code != 0 and "at least 9" in bad.output


def test_the_one_hull_is_qhulls_hull_and_judges_inside_as_its_facets_do():
    """geometry's monotone chain gives Qhull's vertices, counter-clockwise, and the same
    inside/outside verdicts as Qhull's facet equations (the hull the verdict and the scene use)."""
    import numpy as np
    from scipy.spatial import ConvexHull

    from fleetctl.control.geometry import hull_outline

    rng = np.random.default_rng(7)
    for _ in range(300):
        pts = rng.normal(size=(int(rng.integers(3, 12)), 2))
        outline, polygon = hull_outline(pts)
        qhull = ConvexHull(pts)
        assert polygon and {tuple(p) for p in outline} == {tuple(p) for p in pts[qhull.vertices]}
        area2 = np.sum(outline[:, 0] * np.roll(outline[:, 1], -1) - np.roll(outline[:, 0], -1) * outline[:, 1])
        assert area2 > 0  # counter-clockwise
        probes = rng.normal(size=(40, 2)) * 1.2
        eq = qhull.equations
        assert (inside_hull(probes, pts) == np.all(probes @ eq[:, :2].T + eq[:, 2] <= 1e-9, axis=1)).all()
    line = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    assert hull_outline(line)[1] is False
    assert inside_hull(np.array([[1.5, 1.5], [1.5, 1.6]]), line).tolist() == [True, False]
