"""The world of a distributed dry run takes each robot's command from its agent's one
message (docs/distributed.md): what arrives on Zenoh's threads is fed here to its callbacks
directly, so each case is exact and needs no network."""

import math
import struct
from types import SimpleNamespace

import pytest

from conftest import CONFIG
from fleetctl.agents.wire import Keys, agent_payload, cmd_vel
from fleetctl.agents.world import World
from fleetctl.config import load_fleet_with_source

ROW = [0.0] * 24


def _sample(key: str, data: bytes) -> SimpleNamespace:
    """What a Zenoh subscriber's callback is given, as far as the world reads it."""
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: data))


@pytest.fixture
def world():
    fleet, _ = load_fleet_with_source(CONFIG / "sim8.yaml")
    return World(fleet, session=None)


def _message(world: World, rid: str, tick: int, v: float, w: float) -> bytes:
    row = list(ROW)
    row[13], row[14] = v, w
    return agent_payload(world._file_ids.index(rid), tick, tick, 0, 0.0, 0, (0.0,) * 6, row, [], "", "")


def test_each_agent_message_is_its_robots_command_of_that_tick(world):
    keys = Keys(world.keys.prefix)
    world._on_message(_sample(keys.agent("R3"), _message(world, "R3", 5, 0.25, -1.5)))
    assert world._cmd["R3"] == (0.25, -1.5, 5) and world.commands == 1 and world.rejected == 0
    world._on_message(_sample(keys.agent("R3"), _message(world, "R3", -1, 0.1, 0.1)))  # an announcement
    assert world._cmd["R3"] == (0.25, -1.5, 5) and world.commands == 1 and world.rejected == 0
    world._on_message(_sample(keys.agent("R3"), _message(world, "R3", 6, math.nan, 1.0)))
    assert world._cmd["R3"] == (0.0, 0.0, 6)  # an unknown number commands a stop


def test_an_agents_stop_zeroes_its_robot_for_its_last_tick(world):
    keys = Keys(world.keys.prefix)
    world._on_message(_sample(keys.agent("R3"), _message(world, "R3", 9, 0.25, -1.5)))
    world._on_cmd(_sample(keys.cmd_vel("R3"), cmd_vel(0.0, 0.0, 9, 0)))
    assert world._cmd["R3"] == (0.0, 0.0, 9)


def test_junk_is_counted_and_ignored(world):
    keys = Keys(world.keys.prefix)
    good = _message(world, "R3", 5, 0.25, -1.5)
    junk = [
        (keys.agent("R3"), b""),
        (keys.agent("R3"), b"\x01" * 40),
        (keys.agent("R3"), b"\x02" + good[1:]),  # another version
        (keys.agent("R3"), good[:278]),  # shorter than any agent message
        (keys.agent("R3"), _message(world, "R4", 5, 0.25, -1.5)),  # another robot's, on R3's key
        (keys.agent("R3"), good[:2] + struct.pack("<H", 60_000) + good[4:]),  # no robot of the fleet
        (keys.agent("Z9"), good),  # no robot of the fleet
        (keys.cmd_vel("R3"), b"\x01" * 10),
    ]
    for key, data in junk:
        (world._on_message if "/agent/" in key else world._on_cmd)(_sample(key, data))
    assert world.rejected == len(junk) and world.commands == 0
    assert all(cmd == (0.0, 0.0, -1) for cmd in world._cmd.values())
