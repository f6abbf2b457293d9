"""What an agent plugs into: its own link and pose source through the adapter registry,
the world's link for a dry run, the faults a rehearsal injects, and the fleet's time grid."""

from __future__ import annotations

import random
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from fleetctl.agents.net import publisher
from fleetctl.agents.wire import Keys, cmd_vel, dumps
from fleetctl.config import Fleet
from fleetctl.control.laws.base import Law
from fleetctl.registry import (
    POSE_SOURCE_GROUP,
    ROBOT_LINK_GROUP,
    load_adapter,
    validate_settings,
)
from fleetctl.interfaces import AdapterContext, RobotLinkBase
from fleetctl.records import Event
from fleetctl.types import RobotStatus


@dataclass(frozen=True)
class Faults:
    """Faults injected into this agent's outgoing broadcasts (tests, rehearsals).

    delay_s: every broadcast is published this late (rounded up to the agent's next tick);
    loss: the probability that a broadcast is dropped; seed: the drop draws.
    """

    delay_s: float = 0.0
    loss: float = 0.0
    seed: int | None = None


class FaultyPublisher:
    """Puts payloads through a publisher with the injected delay and loss: a payload is put
    at the first ``put`` at least ``delay_s`` after it was given (so rounded up to the
    caller's next tick), or dropped with probability ``loss``."""

    def __init__(self, publisher, faults: Faults, period_ns: int):
        self._pub, self.faults, self._half = publisher, faults, period_ns // 2
        self._rng = random.Random(faults.seed)
        self._outbox: deque[tuple[int, bytes]] = deque()
        self.sent = self.dropped = 0

    def put(self, payload: bytes, now_ns: int) -> None:
        f = self.faults
        if f.loss and self._rng.random() < f.loss:
            self.dropped += 1
        else:
            self._outbox.append((now_ns + round(f.delay_s * 1e9), payload))
        while self._outbox and self._outbox[0][0] <= now_ns + self._half:
            self._pub.put(self._outbox.popleft()[1])
            self.sent += 1

    def undeclare(self) -> None:
        self._pub.undeclare()


def wall_to_mono_ns(wall_ns: int) -> int:
    """A wall-clock instant on this host's monotonic clock."""
    return wall_ns - (time.time_ns() - time.monotonic_ns())


def position_error_m(fleet: Fleet) -> float:
    """How far a position an agent acts on may be from the truth: half the margin between
    d and the hard distance limit, m."""
    d = fleet.avoidance.d
    return 0.5 * (d - (fleet.safety.hard_distance_m or 0.75 * d))


def stage_of(law: Law, i: int) -> int:
    return law.stage(i)


def listens_to(law: Law, i: int) -> list[int]:
    """Whose broadcasts robot i needs: the law's (its graph neighbours)."""
    return law.listens_to(i)


class WorldLink(RobotLinkBase):
    """A robot link to ``fleetctl world``. Each tick's command goes out in the agent's own
    message (the world reads its row's (v, w)), so a send puts nothing; the stop as the
    agent ends is put on ``<prefix>/cmd_vel/<id>``, so the world stops the robot at once."""

    def __init__(self, robot_id: str, session, keys: Keys, lossless: bool = False):
        super().__init__(robot_id)
        self._pub = publisher(session, keys.cmd_vel(robot_id), lossless)
        self._connected = False
        self._said: RobotStatus | None = None
        self.tick = -1

    def _connect(self) -> None:
        self._connected = True

    def _send(self, v: float, w: float) -> None:
        """Nothing to put: the agent's message of this tick carries (v, w)."""

    def _stop(self) -> None:
        self._pub.put(cmd_vel(0.0, 0.0, self.tick, time.time_ns()))

    def _status(self) -> RobotStatus:
        up = self._connected and not self.closed
        if self._said is None or self._said.connected != up:  # asked every tick, changed twice a run
            self._said = RobotStatus(connected=up, link_age_s=0.0, motors_enabled=up, detail="world over zenoh")
        return self._said

    def _close(self) -> None:
        self._pub.undeclare()


def event_payload(event: Event) -> bytes:
    return dumps({**event.to_dict(), "data": dict(event.data)})


def delay_summary(delays_s) -> dict:
    """What an agent's stop event says of the broadcast delays it heard (ms)."""
    if not len(delays_s):
        return {}
    ms = np.asarray(delays_s, dtype=float) * 1e3
    return {"delay_ms_p50": float(np.median(ms)), "delay_ms_p99": float(np.quantile(ms, 0.99)),
            "delay_ms_max": float(ms.max()), "heard": len(ms)}


def open_own_link(fleet: Fleet, robot_id: str, clock) -> object:
    """The fleet's robot link for this robot alone, through the adapter registry."""
    cls = load_adapter(ROBOT_LINK_GROUP, fleet.robot_link.kind)
    return cls(fleet.robot(robot_id), validate_settings(cls, fleet.robot_link.settings),
               AdapterContext(fleet=fleet, clock=clock))


def open_pose_source(fleet: Fleet, clock) -> object:
    """The fleet's pose source (NatNet in the lab), through the adapter registry."""
    cls = load_adapter(POSE_SOURCE_GROUP, fleet.pose_source.kind)
    return cls(validate_settings(cls, fleet.pose_source.settings), AdapterContext(fleet=fleet, clock=clock))

