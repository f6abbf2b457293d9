"""A long run over the real protocols with a fault every few seconds, injected through the
fake lab's own console commands: hidden bodies, stream stops, dropped and corrupted links.

Nothing may crash, every fault must leave its event in the recording (a corrupted link
included), and no pair may come closer than d.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from fleetctl.config import parse_fleet
from fleetctl.reasons import End
from fleetctl.session.run import run_fleet
from fleetctl.sinks.base import Sink
from fleetctl.sinks.recorder import Recorder
from tools.fakelab import FakeLab

pytestmark = pytest.mark.soak  # two minutes of real time: `pytest -m soak`, as .ci/run does

ROOT = Path(__file__).resolve().parents[1]
LAB4 = yaml.safe_load((ROOT / "config" / "lab4.yaml").read_text())
SOAK_S = 120.0

#: What a corrupted link leaves: its errors counted fast, or, when no frame survives for the
#: SIP timeout before they add up, the link lost (both events of that robot).
CORRUPTED = ("link_errors", "link_lost")

#: (t s, console command, robot it concerns, what the recording must show). A fault every
#: 10 s, the robots' own watchdogs and reconnects given time to recover in between.
FAULTS = [
    (8.0, "hide R1", "R1", "stale_pose"),
    (9.0, "show R1", None, None),
    (18.0, "stream off", None, "no_poses"),
    (19.0, "stream on", None, None),
    (28.0, "corrupt R3 3 header,length", "R3", CORRUPTED),
    (38.0, "drop R2", "R2", "link_lost"),
    (48.0, "hide R4 absent", "R4", "stale_pose"),
    (48.6, "show R4", None, None),
    (58.0, "corrupt R1 3 any", "R1", CORRUPTED),
    (68.0, "drop R4", "R4", "link_lost"),
    (78.0, "stream off", None, "no_poses"),
    (78.5, "stream on", None, None),
    (88.0, "hide R2", "R2", "stale_pose"),
    (88.4, "show R2", None, None),
    (98.0, "corrupt R2 3 payload", "R2", CORRUPTED),
    (108.0, "drop R1", "R1", "link_lost"),
]


class Cues(Sink):
    """Sends each console command when its time comes; keeps what the console answered."""

    def __init__(self, lab: FakeLab):
        self.lab, self.todo, self.replies = lab, list(FAULTS), []

    def on_tick(self, record) -> None:
        while self.todo and record.t >= self.todo[0][0]:
            t, command, *_ = self.todo.pop(0)
            self.replies.append((t, command, self.lab.command(command)))


def _events(path: Path) -> list[dict]:
    with path.open("rb") as f:
        return [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/fleet/events"]


def _held(events: list[dict], t: float, robot: str, hold: str) -> bool:
    """Whether ``robot`` was held for ``hold`` at ``t``: its last event of that hold before
    ``t`` held it and no resume from it came between."""
    mine = [e for e in events if e["t"] <= t and robot in e["robots"] and e.get("cause") == hold]
    return bool(mine) and mine[-1]["kind"] == hold


def test_a_long_run_through_every_kind_of_fault(tmp_path):
    data = yaml.safe_load(yaml.safe_dump(LAB4))
    data["limits"] = {"l": 0.15, "v_max": 0.4, "w_max": 0.8}
    record = tmp_path / "soak.mcap"
    with FakeLab(data) as lab:
        # lost links come back on their own, so one drop does not hold the fleet for the rest
        # of the run; a loaded host's stalls hold it too, as overruns (they are not faults here)
        fleet_data = lab.fleet_data(link_resume="auto", link_resume_s=1.0)
        fleet = parse_fleet(yaml.safe_dump(fleet_data), "<soak>")[0]
        cues = Cues(lab)
        result = run_fleet(fleet, dry_run=False, duration_s=SOAK_S, sinks=[cues, Recorder(record)])
    assert result.ending.end is End.DURATION, result.ending
    assert not cues.todo, "every fault was injected"
    assert all("unknown" not in reply.lower() for *_, reply in cues.replies), cues.replies
    events = _events(record)
    for t, command, robot, kind in FAULTS:
        if kind is None:
            continue
        window = [e for e in events if t <= e["t"] <= t + 4.0]
        if kind == "no_poses":
            assert any(e["kind"] == "hold_all" and e["cause"] == "no_poses" for e in window), (command, window)
        else:
            kinds = kind if isinstance(kind, tuple) else (kind,)
            shown = any(e["kind"] in kinds and robot in e["robots"] for e in window)
            # a loaded host's late frames may have held the robot for this very reason already
            assert shown or any(_held(events, t, robot, k) for k in kinds), (command, window)
    assert result.verdict.min_distance >= fleet.avoidance.d, result.verdict.min_distance
    assert np.isfinite(result.verdict.min_distance)
