"""Late means held: a simulated robot whose last command is older than its command
timeout stops by itself, on the simulated clock's own timeline; a loop that commands
every period never meets the timeout."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from fleetctl.config import parse_fleet
from fleetctl.control.kinematics import integrate_arc
from fleetctl.errors import ConfigError
from fleetctl.session.adapters import open_adapters
from fleetctl.clock import SimClock
from fleetctl.session.run import run_fleet

MS = 1_000_000  # ns


def _fleet(sim8_path, **settings):
    data = yaml.safe_load(sim8_path.read_text())
    if settings:
        data["robot_link"] = {"kind": "sim", "settings": settings}
    return parse_fleet(yaml.safe_dump(data, sort_keys=False))[0]


class Sim:
    """A fleet's simulated robots on a SimClock, connected; ``pose`` reads the pose source."""

    def __init__(self, fleet):
        self.clock = SimClock()
        self.source, self.links, _, _ = open_adapters(fleet, self.clock, dry_run=True)
        self.source.start()
        for link in self.links.values():
            link.connect()

    def pose(self, rid: str) -> np.ndarray:
        body = self.source.latest().bodies[rid]
        return np.array([body.x, body.y, body.theta])

    def close(self) -> None:
        for link in self.links.values():
            link.close()
        self.source.close()


@pytest.fixture
def sim(sim8_path):
    """Factory of :class:`Sim` (sim8, the fleet's robot_link.settings from keywords)."""
    opened: list[Sim] = []

    def make(fleet=None, **settings) -> Sim:
        opened.append(Sim(fleet or _fleet(sim8_path, **settings)))
        return opened[-1]

    yield make
    for s in opened:
        s.close()


def _arc(pose: np.ndarray, v: float, w: float, dt_ns: int) -> np.ndarray:
    """The exact arc over dt_ns, timed as the world times it (ns, then s)."""
    return np.array([float(c) for c in integrate_arc(*pose, v, w, dt_ns * 1e-9)])


def test_a_robot_left_without_commands_moves_for_the_timeout_then_stops(sim):
    s = sim()  # sim8: 100 Hz, so three periods: 30 ms
    start, still = s.pose("R1"), s.pose("R2")
    s.links["R1"].send(0.2, 1.0)
    s.clock.advance(1000 * MS)
    assert np.array_equal(s.pose("R1"), _arc(start, 0.2, 1.0, 30 * MS))  # not the whole second
    assert np.array_equal(s.pose("R2"), still)  # never commanded: never moved, no timeout
    assert s.links["R1"].status().detail == "simulated; command_timeouts=1"
    assert s.links["R2"].status().detail == "simulated"
    stopped = s.pose("R1")
    s.clock.advance(1000 * MS)
    assert np.array_equal(s.pose("R1"), stopped)


def test_the_next_command_after_a_timeout_drives_again(sim):
    s = sim()
    start = s.pose("R1")
    s.links["R1"].send(0.3, 0.0)
    s.clock.advance(100 * MS)
    held = s.pose("R1")
    s.links["R1"].send(0.3, 0.0)
    s.clock.advance(10 * MS)
    assert np.array_equal(held, _arc(start, 0.3, 0.0, 30 * MS))
    assert np.array_equal(s.pose("R1"), _arc(held, 0.3, 0.0, 10 * MS))
    assert s.links["R1"].status().detail == "simulated; command_timeouts=1"


def test_commands_every_period_are_integrated_whole(sim):
    s = sim()
    expected = s.pose("R1")
    for _ in range(200):  # 2 s at 100 Hz, far beyond the 30 ms timeout
        s.links["R1"].send(0.25, -0.5)
        s.clock.advance(10 * MS)
        expected = _arc(expected, 0.25, -0.5, 10 * MS)
        assert np.array_equal(s.pose("R1"), expected)
    assert s.links["R1"].status().detail == "simulated"


def test_the_fleet_level_send_holds_for_the_timeout_too(sim):
    s = sim()
    group = s.links["R3"].fleet_links()
    rows = np.array([group.ids.index("R3"), group.ids.index("R4")])
    start = {rid: s.pose(rid) for rid in ("R3", "R4")}
    group.send(rows, np.array([0.1, 0.2]), np.array([0.0, 2.0]))
    s.clock.advance(45 * MS)
    assert np.array_equal(s.pose("R3"), _arc(start["R3"], 0.1, 0.0, 30 * MS))
    assert np.array_equal(s.pose("R4"), _arc(start["R4"], 0.2, 2.0, 30 * MS))
    statuses = group.statuses()
    assert [group.status(statuses, k).detail for k in rows] == ["simulated; command_timeouts=1"] * 2


def test_the_fleet_files_setting_sets_the_timeout(sim):
    s = sim(command_timeout_s=0.25)
    start = s.pose("R1")
    s.links["R1"].send(0.2, 0.5)
    s.clock.advance(600 * MS)
    assert np.array_equal(s.pose("R1"), _arc(start, 0.2, 0.5, 250 * MS))


def test_a_slow_fleet_gets_three_of_its_periods(sim, sim8_path):
    data = yaml.safe_load(sim8_path.read_text())
    data["rate_hz"] = 10
    s = sim(parse_fleet(yaml.safe_dump(data))[0])
    start = s.pose("R1")
    s.links["R1"].send(0.2, 0.0)
    s.clock.advance(1000 * MS)
    assert np.array_equal(s.pose("R1"), _arc(start, 0.2, 0.0, 300 * MS))


@pytest.mark.parametrize("settings, message", [
    ("{command_timeout_s: -0.1}", "greater than 0"),
    ("{command_timeout: 0.1}", "Extra inputs are not permitted"),
])
def test_a_bad_setting_names_the_file_line_and_key(sim8_path, settings, message):
    lines = sim8_path.read_text().splitlines()
    at = lines.index("robot_link: {kind: sim}")
    lines[at] = f"robot_link: {{kind: sim, settings: {settings}}}"
    with pytest.raises(ConfigError) as err:
        parse_fleet("\n".join(lines), "sim8.yaml")
    (problem,) = err.value.problems
    key = settings.strip("{}").split(":")[0]
    assert str(problem).startswith(f"sim8.yaml:{at + 1}: robot_link.settings.{key}: ")
    assert message in problem.message


def test_a_dry_run_that_commands_every_period_is_unchanged_by_the_timeout(sim8_path):
    """The same run with the default timeout and with one no run meets: bit for bit."""
    worlds = []
    for settings in ({}, {"command_timeout_s": 1e6}):
        shared: dict = {}
        result = run_fleet(_fleet(sim8_path, **settings), dry_run=True, duration_s=5.0, shared=shared)
        assert result.ticks == 501
        worlds.append(shared["sim.world"])
    default, never = worlds
    assert default.timeout_ns == 30 * MS and never.timeout_ns == round(1e6 * 1e9)
    assert np.array_equal(default.pose, never.pose)
    assert not default.timeouts.any()
