"""A real-time agent never drives on stale data: a late tick holds its robot at once, and a
pose frame is too old once the fastest robot can have moved half the margin between d and
the hard limit (docs/distributed.md, "Timing"). One agent on a loopback Zenoh session, its
ticks called with chosen times: the rules, not the host's speed, decide."""

import json
import math
import threading

import numpy as np
import pytest
import yaml
import zenoh

from conftest import CONFIG
from fleetctl.agents.agent import Agent
from fleetctl.agents.links import position_error_m
from fleetctl.agents.net import config_for, free_loopback_port
from fleetctl.agents.wire import FrameMsg, decode_row
from fleetctl.config import parse_fleet

V_MAX, W_MAX, L = 0.5, 2.0, 0.15
PERIOD_NS = 10_000_000


@pytest.fixture
def fleet():
    data = yaml.safe_load((CONFIG / "sim8.yaml").read_text())
    data["limits"] = {"l": L, "v_max": V_MAX, "w_max": W_MAX}
    return parse_fleet(yaml.safe_dump(data))[0]


@pytest.fixture
def main_leader(fleet):
    """R8, the main leader (it hears no one, so only its own pose and time can hold it),
    with its rows and events collected from the session."""
    session = zenoh.open(config_for(fleet.telemetry.model_copy(update={"listen": [f"tcp/127.0.0.1:{free_loopback_port()}"]})))
    rows, events, got = [], [], threading.Condition()

    ids = [r.id for r in fleet.robots]

    def collect(into, decode):
        def take(sample):
            with got:
                into.append(decode(sample.payload.to_bytes()))
                got.notify_all()
        return take

    subs = [session.declare_subscriber("fleetctl/sim8/agent/R8", collect(rows, lambda b: decode_row(b, ids))),
            session.declare_subscriber("fleetctl/sim8/events", collect(events, json.loads))]
    agent = Agent(fleet, "R8", session)
    agent.link.connect()
    agent._t0_mono = 0
    yield agent, rows, events, got
    for sub in subs:
        sub.undeclare()
    session.close()


def _tick(agent, rows, got, k: int, late_s: float = 0.0, frame_age_s: float = 0.0) -> dict:
    """Tick k with its frame ``frame_age_s`` old and its start ``late_s`` after its deadline."""
    deadline = k * PERIOD_NS
    start = deadline + round(late_s * 1e9)
    pose = np.array([agent.fleet.start_pose(rid) for rid in agent.file_ids], dtype=float)
    agent.inbox.newest_frame = (FrameMsg(k, frame_age_s, 0, pose, np.ones(len(pose), bool)), start)
    agent._tick(k, deadline, start)
    with got:
        assert got.wait_for(lambda: any(r["tick"] == k for r in rows), timeout=60.0)
        return next(r for r in rows if r["tick"] == k)


def test_the_oldest_usable_frame_follows_from_the_speed_bound(fleet):
    bound = math.hypot(V_MAX, L * W_MAX)
    assert fleet.speed_bounds(["R1", "R8"])[1].tolist() == pytest.approx([bound, bound], rel=1e-15)
    assert position_error_m(fleet) == pytest.approx(0.5 * (0.2 - 0.15))
    agent = Agent(fleet, "R8", session=_NoSession())
    assert agent.max_frame_age_s == pytest.approx(0.025 / bound)  # 43 ms at 0.5 m/s and 2 rad/s


def test_a_late_tick_holds_the_robot_at_once_and_says_so(main_leader):
    agent, rows, events, got = main_leader
    on_time = _tick(agent, rows, got, 1)
    assert not on_time["stopped"] and on_time["v"] != 0.0
    late = _tick(agent, rows, got, 2, late_s=agent.fleet.safety.overrun_s + 0.001)
    assert late["stopped"] and (late["v"], late["w"]) == (0.0, 0.0) and "overrun" in late["holds"]
    with got:
        assert got.wait_for(lambda: any(e.get("cause") == "overrun" for e in events), timeout=60.0)
    said = next(e for e in events if e.get("cause") == "overrun")
    assert said["robots"] == ["R8"] and "overrun" in said["reason"], said


def test_a_frame_older_than_the_speed_bound_allows_holds_the_robot(main_leader):
    agent, rows, events, got = main_leader
    limit = agent.max_frame_age_s
    assert limit < agent.fleet.safety.pose_timeout_s  # the pose timeout alone would not hold it
    assert not _tick(agent, rows, got, 1, frame_age_s=0.9 * limit)["stopped"]
    old = _tick(agent, rows, got, 2, frame_age_s=1.1 * limit)
    assert old["stopped"] and not old["pose_valid"] and "stale_pose" in old["holds"]


class _NoSession:
    """Enough of a session to build an agent that is never opened."""

    def declare_publisher(self, *_a, **_k):
        return None
