"""Simulated pose source and loopback robots that share one simulated world.

The robots integrate the unicycle exactly between commands (constant (v, w) arcs); the
pose source samples the world like a mocap system would, with optional noise, latency and
frame loss (the fleet file's ``sim`` section). Both stamp times with the run's clock, so a
dry run on a simulated clock and a real-time run take the same path.

At scale the fleet, not the robot, is the unit: a frame's bodies are a view over the
world's arrays (:class:`BodyArrays`, built into ``BodyPose`` objects only when read one
by one), and the links declare the ``fleet_links`` capability, through which the loop
sends every command and reads every status as arrays in one call (:class:`SimFleetLinks`).
Each link still works alone, as any robot link does.

Like a real robot's driver, a simulated robot whose last command is older than its
command timeout (``robot_link.settings.command_timeout_s``; by default three periods of
the fleet's rate, at least 30 ms) stops by itself: the world integrates the last command
only up to its time plus the timeout. A loop that commands every period never meets it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from fleetctl import (
    EMPTY_FRAME,
    INITIAL_POSES_KEY,
    AdapterContext,
    BodyArrays,
    LinkDescription,
    PoseFrame,
    PoseSourceBase,
    PoseSourceError,
    RobotLinkBase,
    RobotStatus,
    integrate_arc,
)

__all__ = ["BodyArrays", "SimFleetLinks", "SimLinkSettings", "SimPoseSource", "SimRobotLink", "SimWorld"]

_WORLD_KEY = "sim.world"

#: The capability of a link that belongs to a fleet-level link object (``fleet_links()``):
#: the loop then sends and reads statuses for all its robots at once.
FLEET_LINKS = "fleet_links"

#: The default command timeout: this many periods of the fleet's rate, and at least
#: MIN_COMMAND_TIMEOUT_S (s), so one late tick never stops a robot.
COMMAND_TIMEOUT_PERIODS = 3
MIN_COMMAND_TIMEOUT_S = 0.03


class SimLinkSettings(BaseModel):
    """Settings of the simulated robots (the fleet file's ``robot_link.settings``)."""

    model_config = ConfigDict(extra="forbid")

    command_timeout_s: float | None = Field(
        None, gt=0,
        description="A robot whose last command is older than this, s, stops by itself, as a real "
        "robot's driver stops it; None: three periods of the fleet's rate_hz, at least 0.03 s.",
    )

    def timeout_s(self, rate_hz: float) -> float:
        """The command timeout, s, for a loop at ``rate_hz``."""
        if self.command_timeout_s is not None:
            return self.command_timeout_s
        return max(COMMAND_TIMEOUT_PERIODS / rate_hz, MIN_COMMAND_TIMEOUT_S)


@dataclass
class _Snapshot:
    t_ns: int
    pose: np.ndarray  # n×3: x, y, theta of the wheel-axis midpoint


class SimWorld:
    """The true state of every simulated robot, advanced lazily to the clock's time."""

    def __init__(self, context: AdapterContext):
        fleet = context.fleet
        self.clock = context.clock
        self.ids = [r.id for r in fleet.robots]
        self.index = {rid: k for k, rid in enumerate(self.ids)}
        self.pose = self._initial(context)
        self.cmd = np.zeros((len(self.ids), 2))
        self.t_ns = self.clock.now_ns()
        self.timeout_ns = round(SimLinkSettings().timeout_s(fleet.rate_hz) * 1e9)
        self.cmd_until_ns = np.full(len(self.ids), self.t_ns)  # each command holds until then
        self._until_min = self.t_ns  # the soonest of them: none runs out before it
        self.timeouts = np.zeros(len(self.ids), dtype=np.int64)  # commands that ran out
        self.expirations = 0  # advances in which some ran out
        keep = int(fleet.sim.latency_s * fleet.rate_hz) + 4
        self.history: deque[_Snapshot] = deque([_Snapshot(self.t_ns, self.pose.copy())], maxlen=max(keep, 4))

    @staticmethod
    def _initial(context: AdapterContext) -> np.ndarray:
        """Start poses: measured ones handed over in ``shared``, else the fleet's sim.initial."""
        fleet = context.fleet
        given = context.shared.get(INITIAL_POSES_KEY) or {}
        missing = [r.id for r in fleet.robots if r.id not in given and r.id not in fleet.sim.initial]
        if missing:
            raise PoseSourceError(f"sim.initial has no start pose for {', '.join(missing)} (needed by a dry run)")
        return np.array([given.get(r.id) or fleet.start_pose(r.id) for r in fleet.robots], dtype=float)

    @classmethod
    def of(cls, context: AdapterContext) -> SimWorld:
        """The run's one world, created by whichever simulated adapter opens first."""
        world = context.shared.get(_WORLD_KEY)
        if world is None:
            world = context.shared[_WORLD_KEY] = cls(context)
        return world

    def advance(self, until_ns: int | None = None) -> None:
        """Move every robot on to the clock's time (or to ``until_ns``, not past it)."""
        now = self.clock.now_ns() if until_ns is None else min(until_ns, self.clock.now_ns())
        if now <= self.t_ns:
            return
        dt = (now - self.t_ns) * 1e-9
        expired = self._expiring(now)
        if expired is not None:  # those move only until their command runs out
            dt = np.where(expired, np.maximum(self.cmd_until_ns - self.t_ns, 0) * 1e-9, dt)
        x, y, th = integrate_arc(self.pose[:, 0], self.pose[:, 1], self.pose[:, 2], self.cmd[:, 0], self.cmd[:, 1], dt)
        # a new array each advance, never written after: the snapshot and the links' statuses share it
        pose = self.pose = np.empty_like(self.pose)
        pose[:, 0], pose[:, 1], pose[:, 2] = x, y, th
        if expired is not None:
            self.cmd[expired] = 0.0
            self.timeouts += expired
            self.expirations += 1
        self.t_ns = now
        self.history.append(_Snapshot(now, pose))

    def _expiring(self, now: int) -> np.ndarray | None:
        """Which moving robots' commands run out before ``now`` (None: none, the usual case)."""
        if self._until_min >= now:
            return None
        late = self.cmd_until_ns < now
        late &= self.cmd.any(axis=1)
        return late if np.count_nonzero(late) else None

    def command(self, robot_id: str, v: float, w: float) -> None:
        self.advance()
        k = self.index[robot_id]
        self.cmd[k] = (v, w)
        self.cmd_until_ns[k] = self.t_ns + self.timeout_ns
        self._until_min = int(self.cmd_until_ns.min())

    def command_many(self, rows: np.ndarray, v: np.ndarray, w: np.ndarray) -> None:
        """Commands for the robots ``rows`` (indices in world order, or a slice), all at one instant."""
        self.advance()
        self.cmd[rows, 0] = v
        self.cmd[rows, 1] = w
        until = self.t_ns + self.timeout_ns
        self.cmd_until_ns[rows] = until
        self._until_min = until if isinstance(rows, slice) and rows == slice(None) else int(self.cmd_until_ns.min())

    def snapshot_at(self, t_ns: int) -> _Snapshot:
        """The newest snapshot taken at or before t_ns (the oldest kept, if none)."""
        for snap in reversed(self.history):
            if snap.t_ns <= t_ns:
                return snap
        return self.history[0]


class SimPoseSource(PoseSourceBase):
    """Mocap-like poses of the simulated robots: ``fleet.sim`` sets noise, latency, loss.

    With ``pacing: fixed`` each ``latest()`` samples the world now. With ``pacing: frames``
    the source streams at the fleet's ``rate_hz``, the rate the lab's mocap is expected at:
    frame k arrives at start + k/rate_hz on the run's clock (the world sampled then, less
    the latency), and ``wait_frame`` waits for the next one, so a dry run on a simulated
    clock is frame-paced and deterministic.
    """

    def __init__(self, settings, context: AdapterContext):
        super().__init__()
        self._context = context
        self._sim = context.fleet.sim
        self._rng = np.random.default_rng(self._sim.seed)
        self._names = tuple(r.body_key for r in context.fleet.robots)  # world order
        self._name_index = {name: k for k, name in enumerate(self._names)}
        self._valid = np.ones(len(self._names), dtype=bool)
        self._world: SimWorld | None = None
        self._last: PoseFrame | None = None
        self._frames = 0
        self._lost = 0
        self._streams = getattr(context.fleet, "pacing", "fixed") == "frames"
        self._frame_ns = round(1e9 / context.fleet.rate_hz)
        self._grid0_ns = 0
        self._next_k = 0  # the next frame of the grid not yet delivered
        self._woken = False

    def _start(self) -> None:
        self._world = SimWorld.of(self._context)
        self._grid0_ns = self._world.clock.now_ns()

    def _latest(self) -> PoseFrame:
        if self._streams:
            return self._last if self._last is not None else EMPTY_FRAME
        world = self._world
        world.advance()
        now = world.clock.now_ns()
        if self._last is not None and self._rng.random() < self._sim.loss:
            self._lost += 1
            return self._last
        return self._sample(now, self._frames + 1)

    def _sample(self, now: int, number: int) -> PoseFrame:
        """The world as the mocap sees it at ``now`` (latency, noise), frame ``number``."""
        world = self._world
        snap = world.snapshot_at(now - int(self._sim.latency_s * 1e9))
        pose = snap.pose
        if self._sim.noise_m or self._sim.noise_rad:
            noise = self._rng.normal(0.0, 1.0, pose.shape) * (self._sim.noise_m, self._sim.noise_m, self._sim.noise_rad)
            pose = pose + noise
        # a snapshot's array is never written after it is taken, so the frame may share it
        bodies = BodyArrays(self._names, pose, self._valid, self._name_index)
        self._frames += 1
        self._last = PoseFrame(bodies, snap.t_ns, now, number, {"simulated": self._sim.latency_s})
        return self._last

    def wait_frame(self, deadline_ns: int) -> bool:
        """Wait for the next frame of the grid (the newest arrived, if any: coalesced) until
        ``deadline_ns``; a lost frame is waited past."""
        self._check_open()
        clock = self._world.clock
        while not self._woken:
            arrived = (clock.now_ns() - self._grid0_ns) // self._frame_ns
            k = max(self._next_k, arrived)
            due = self._grid0_ns + k * self._frame_ns
            if due > deadline_ns:
                clock.sleep_until(deadline_ns)
                return False
            clock.sleep_until(due)
            self._next_k = k + 1
            self._world.advance(due)  # a coalesced frame's time may be past: the world as it was then
            if self._last is not None and self._rng.random() < self._sim.loss:
                self._lost += 1
                continue
            self._sample(due, k + 1)
            return True
        return False

    def wake(self) -> None:
        self._woken = True
        self._world.clock.interrupt()

    def status(self) -> dict:
        return {"frames": self._frames, "lost": self._lost}


class SimFleetLinks:
    """Every simulated robot of one world as arrays (the ``fleet_links`` capability).

    ids: the robots, world order. ``member(robot_id)``: the link object it speaks for (a
    wrapper around that link is not it, so the loop drives the wrapper robot by robot).
    ``send(rows, v, w)`` commands the robots ``rows`` (indices
    into ids) and returns which of them could not be commanded (a closed link);
    ``statuses()`` the links' status fields as arrays over ids; ``status(k)`` one robot's
    :class:`RobotStatus` from such arrays.
    """

    def __init__(self, world: SimWorld):
        self.world = world
        self.ids = tuple(world.ids)
        n = len(self.ids)
        self.opened = np.zeros(n, dtype=bool)  # connect() was called
        self.closed = np.zeros(n, dtype=bool)
        self._members: dict[str, SimRobotLink] = {}
        # what no simulated link ever reports otherwise, shared by every statuses() (read-only)
        self._never = _read_only(np.zeros(n, dtype=bool))
        self._no_battery = _read_only(np.full(n, np.nan))
        self._link_age = np.full(n, np.inf)  # 0 once opened (the loopback answers at once)
        self._rows = np.arange(n)
        self._every_rows: tuple = (None, False)  # the last read-only rows sent, and whether it is every robot
        self._snapshots: dict | None = None  # statuses()'s read-only arrays until a link or a count changes

    def member(self, robot_id: str) -> SimRobotLink | None:
        return self._members.get(robot_id)

    @classmethod
    def of(cls, world: SimWorld) -> SimFleetLinks:
        links = getattr(world, "_fleet_links", None)
        if links is None:
            links = world._fleet_links = cls(world)
        return links

    def send(self, rows: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        every = self._every(rows)
        failed = self.closed.copy() if every else self.closed[rows]
        if np.count_nonzero(failed):
            ok = ~failed
            rows, v, w, every = rows[ok], v[ok], w[ok], False
        self.world.command_many(slice(None) if every else rows, v, w)  # a slice: no gather or scatter
        return failed

    def _every(self, rows: np.ndarray) -> bool:
        """Whether ``rows`` is every robot in order (a read-only one, the loop's, compared once)."""
        if rows is self._every_rows[0]:
            return self._every_rows[1]
        every = len(rows) == len(self.ids) and np.array_equal(rows, self._rows)
        if not rows.flags.writeable:
            self._every_rows = (rows, every)
        return every

    def statuses(self) -> dict[str, np.ndarray]:
        """Read-only arrays, shared by the reads until a link connects or closes or a command runs out."""
        snap, world = self._snapshots, self.world
        if snap is None or snap["expirations"] != world.expirations:
            up = self.opened & ~self.closed
            snap = self._snapshots = {name: _read_only(a) for name, a in (
                ("connected", up), ("link_age_s", self._link_age.copy()), ("known", self.opened.copy()),
                ("command_timeouts", world.timeouts.copy()))}
            snap["expirations"] = world.expirations
        return {"connected": snap["connected"], "lost": self._never, "link_age_s": snap["link_age_s"],
                "battery_v": self._no_battery, "stalled": self._never, "motors_enabled": snap["connected"],
                "odometry": self.world.pose, "known": snap["known"], "command_timeouts": snap["command_timeouts"]}

    @staticmethod
    def status(arrays: Mapping[str, np.ndarray], k: int) -> RobotStatus:
        """What ``SimRobotLink.status()`` reported when ``arrays`` were read."""
        if not arrays["known"][k]:
            return RobotStatus()
        x, y, th = arrays["odometry"][k]
        up = bool(arrays["connected"][k])
        return RobotStatus(connected=up, link_age_s=0.0, odometry=(float(x), float(y), float(th)),
                           motors_enabled=up, detail=_detail(int(arrays["command_timeouts"][k])))


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _detail(timeouts: int) -> str:
    return f"simulated; command_timeouts={timeouts}" if timeouts else "simulated"


class SimRobotLink(RobotLinkBase):
    """A loopback robot: commands move the simulated world's robot exactly, each for at
    most the command timeout (:class:`SimLinkSettings`)."""

    Settings = SimLinkSettings
    capabilities = frozenset({FLEET_LINKS})

    def __init__(self, robot, settings: SimLinkSettings | dict | None, context: AdapterContext):
        super().__init__(robot.id)
        self.settings = settings if isinstance(settings, SimLinkSettings) else SimLinkSettings.model_validate(settings or {})
        self._context = context
        self._world: SimWorld | None = None
        self._fleet: SimFleetLinks | None = None

    def _connect(self) -> None:
        self._world = SimWorld.of(self._context)
        # one setting for the fleet's links, so whichever connects sets the world's timeout
        self._world.timeout_ns = round(self.settings.timeout_s(self._context.fleet.rate_hz) * 1e9)
        self._fleet = SimFleetLinks.of(self._world)
        k = self._world.index[self.robot_id]
        self._fleet.opened[k] = True
        self._fleet._link_age[k] = 0.0
        self._fleet._members[self.robot_id] = self
        self._fleet._snapshots = None  # the statuses change: rebuilt at the next read

    def describe(self) -> LinkDescription:
        """Every command carried at once, exactly; the robot stops after the command timeout."""
        return LinkDescription(command_timeout_s=self.settings.timeout_s(self._context.fleet.rate_hz))

    def fleet_links(self) -> SimFleetLinks | None:
        """The fleet-level links this robot belongs to (None before ``connect``)."""
        return self._fleet

    def _send(self, v: float, w: float) -> None:
        self._world.command(self.robot_id, v, w)

    def _stop(self) -> None:
        if self._world is not None:
            self._world.command(self.robot_id, 0.0, 0.0)

    def _close(self) -> None:
        if self._fleet is not None:
            self._fleet.closed[self._world.index[self.robot_id]] = True
            self._fleet._snapshots = None

    def _status(self) -> RobotStatus:
        if self._world is None:
            return RobotStatus()
        k = self._world.index[self.robot_id]
        x, y, th = self._world.pose[k]
        return RobotStatus(
            connected=not self.closed,
            link_age_s=0.0,
            odometry=(float(x), float(y), float(th)),
            motors_enabled=not self.closed,
            detail=_detail(int(self._world.timeouts[k])),
        )
