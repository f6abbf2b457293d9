"""An agent's row of the tick (session/tick.py ``Rows``), built once and reused: every tick
gives the very numbers, holds and events of a row built afresh for that tick, while the
link's status, the pose and the neighbours' freshness come and go."""

import numpy as np
import pytest

from fleetctl import RobotStatus
from fleetctl.config import load_fleet_with_source
from fleetctl.control.kinematics import front_point
from fleetctl.control.law import Broadcast, ContainmentLaw
from fleetctl.session.gate import SafetyGate
from fleetctl.session.tick import LimitArrays, Rows, TickInput, run_tick

OK = RobotStatus(connected=True, link_age_s=0.0, motors_enabled=True)
LOST = RobotStatus(connected=True, lost=True, link_age_s=1.0, motors_enabled=True)
LOW = RobotStatus(connected=True, link_age_s=0.0, motors_enabled=True, battery_v=5.0)
COUNTING = RobotStatus(connected=True, link_age_s=0.0, motors_enabled=True, counters={"timeouts": 9})
PERIOD_S = 0.01


@pytest.fixture
def sim8(sim8_path):
    return load_fleet_with_source(sim8_path)[0]


def _script(n_ticks: int):
    """Per tick: the row's link status, pose fresh, neighbours heard fresh, last send failed."""
    for k in range(n_ticks):
        status = LOST if 5 <= k < 8 else LOW if 12 <= k < 14 else COUNTING if k >= 20 else OK
        yield status, not 9 <= k < 11, k % 7 != 3, k == 16


def _ticks(fleet, rid: str, rows_of, n_ticks: int = 26):
    law = ContainmentLaw(fleet.law_spec())
    ids = law.graph.ids
    limits, i = LimitArrays.of(fleet, ids), ids.index(rid)
    gate = SafetyGate(fleet, ids, limits.l)
    pose = np.array([fleet.start_pose(r) for r in ids], dtype=float)
    heard, outs = Broadcast.silent(len(ids)), []
    for k, (status, fresh, heard_fresh, failed) in enumerate(_script(n_ticks)):
        p = pose + 0.01 * k
        z = front_point(p[:, 0], p[:, 1], p[:, 2], limits.l)
        inp = TickInput(k * PERIOD_S, heard.heard(z, p[:, 2]), z, np.array([fresh]), [status], np.array([failed]),
                        0.0, np.array([heard_fresh]))
        out = run_tick(law, gate, limits, inp, rows=rows_of(i, len(ids), limits))
        outs.append(out)
        heard = out.broadcast
    return outs


@pytest.mark.parametrize("rid", ["R1", "R5", "R8"])
def test_a_row_built_once_ticks_as_one_built_every_tick(sim8, rid):
    kept = {}

    def once(i, n, limits):
        return kept.setdefault("rows", Rows([i], n, limits))

    reused = _ticks(sim8, rid, once)
    fresh = _ticks(sim8, rid, lambda i, n, limits: [i])
    for k, (a, b) in enumerate(zip(reused, fresh)):
        for name in ("v", "w", "u", "saturated", "stopped"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), (k, name)
        for name in ("z", "nu", "theta", "w"):
            assert getattr(a.broadcast, name).tobytes() == getattr(b.broadcast, name).tobytes(), (k, name)
        assert a.decision.holds == b.decision.holds, k
        assert [(e.kind, e.robots, e.reason) for e in a.decision.events] == \
               [(e.kind, e.robots, e.reason) for e in b.decision.events], k
    held = [bool(out.stopped[0]) for out in reused]
    assert any(held) and not all(held)  # the script held the robot, and let it move


def test_the_stand_ins_are_read_only_and_kept_while_the_row_repeats(sim8):
    ids = ContainmentLaw(sim8.law_spec()).graph.ids
    rows = Rows([2], len(ids), LimitArrays.of(sim8, ids))
    first, again, lost = rows.statuses([OK]), rows.statuses([OK]), rows.statuses([LOST])
    assert again is first and lost is not first
    assert lost.lost.tolist() == [k == 2 for k in range(len(ids))]
    assert not any(getattr(first, name).flags.writeable for name in first.ARRAYS)
    counted = rows.statuses([COUNTING])
    assert counted.counters[2] == {"timeouts": 9} and counted.counters.count(None) == len(ids) - 1
    assert rows._flag(True, np.array([False])).tolist() == [k != 2 for k in range(len(ids))]
