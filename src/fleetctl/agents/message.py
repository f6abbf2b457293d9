"""An agent's one message of a tick (docs/distributed.md), from what its tick saw and
computed: the broadcast as the tick made it (ν = 0 while held), then the row of the tick.

Made every tick, so what does not change between ticks is kept: the neighbours' indices
on the wire, and the text of the holds (the gate keeps one ``HoldState`` until a hold
changes).
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np

from fleetctl.agents.hearing import Heard
from fleetctl.agents.wire import (LINK_CONNECTED, LINK_LOST, MOTORS_ENABLED, POSE_VALID, SATURATED, SEND_FAILED,
                                  STOPPED, agent_payload)
from fleetctl.records import HoldState
from fleetctl.session.tick import TickOutput
from fleetctl.types import RobotStatus


class Seen(NamedTuple):
    """What robot i's tick took in: the fleet's poses (n×3) and front points (n×2), whether
    its own pose was fresh, the frame's age (s), the tick's lateness (s), its link's status
    and how it heard its neighbours."""

    pose: np.ndarray
    z: np.ndarray
    fresh: bool
    age_s: float
    lateness_s: float
    status: RobotStatus
    hearing: Heard


class TickMessage:
    """Robot ``i``'s messages; ``wire_index``: its index in the fleet file, ``to_file``:
    every robot's index there (the wire names robots by it)."""

    def __init__(self, robot_id: str, i: int, wire_index: int, to_file: dict[str, int]):
        self.robot_id, self.i, self.wire_index, self._to_file = robot_id, i, wire_index, to_file
        self._holds_of: HoldState | None = None
        self._holds_said = ""

    def payload(self, k: int, t: float, frame: int, done: TickOutput, seen: Seen, send_failed: bool,
                work_ns: int) -> bytes:
        """Tick k's message. send_failed: the link's last send failed; work_ns: the tick's
        start (``perf_counter_ns``), for its compute time."""
        b, i, law, status = done.broadcast, self.i, done.law, seen.status
        flags = ((STOPPED if done.stopped[0] else 0) | (POSE_VALID if seen.fresh else 0)
                 | (SATURATED if done.saturated[0] else 0) | (SEND_FAILED if send_failed else 0)
                 | (LINK_CONNECTED if status.connected else 0) | (LINK_LOST if status.lost else 0)
                 | (MOTORS_ENABLED if status.motors_enabled else 0))
        ref, pose, z = law.reference, seen.pose[i], seen.z[i]
        # the row's 24 numbers as floats, packed at once (numpy's element writes cost more)
        row = (*pose.tolist(), *z.tolist(), *law.target[i].tolist(), *law.nominal[i].tolist(),
               *law.repulsive[i].tolist(), *done.u[0].tolist(), float(done.v[0]), float(done.w[0]),
               seen.age_s, seen.lateness_s, (time.perf_counter_ns() - work_ns) * 1e-9, *ref.p.tolist(), *ref.v.tolist(),
               status.link_age_s if math.isfinite(status.link_age_s) else math.nan,
               math.nan if status.battery_v is None else status.battery_v)
        lag = seen.hearing.lag_ticks
        heard = [(self._to_file[rid], age_s, lag[rid]) for rid, age_s in seen.hearing.age_s.items()]
        return agent_payload(self.wire_index, k, frame, time.time_ns(), t, flags,
                             (*b.z[i].tolist(), *b.nu[i].tolist(), float(b.theta[i]), float(b.w[i])), row, heard,
                             self.holds_text(done.decision.holds), status.detail)

    def holds_text(self, holds: HoldState) -> str:
        """Why this robot is held after the tick: its own holds, then the fleet's."""
        if holds is not self._holds_of:
            self._holds_of = holds
            self._holds_said = ",".join(sorted(h.value for h in holds.robot.get(self.robot_id, ()))
                                        + sorted(h.value for h in holds.fleet))
        return self._holds_said
