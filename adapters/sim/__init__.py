"""Simulated pose source and loopback robots that share one simulated world.

The robots integrate the unicycle exactly between commands (constant (v, w) arcs); the
pose source samples the world like a mocap system would, with optional noise, latency and
frame loss (the fleet file's ``sim`` section). Both stamp times with the run's clock, so a
dry run on a simulated clock and a real-time run take the same path.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from fleetctl import (
    INITIAL_POSES_KEY,
    AdapterContext,
    BodyPose,
    PoseFrame,
    PoseSourceBase,
    PoseSourceError,
    RobotLinkBase,
    RobotStatus,
    integrate_arc,
)

__all__ = ["SimPoseSource", "SimRobotLink", "SimWorld"]

_WORLD_KEY = "sim.world"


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

    def advance(self) -> None:
        now = self.clock.now_ns()
        if now <= self.t_ns:
            return
        dt = (now - self.t_ns) * 1e-9
        x, y, th = integrate_arc(self.pose[:, 0], self.pose[:, 1], self.pose[:, 2], self.cmd[:, 0], self.cmd[:, 1], dt)
        self.pose = np.stack([x, y, th], axis=-1)
        self.t_ns = now
        self.history.append(_Snapshot(now, self.pose.copy()))

    def command(self, robot_id: str, v: float, w: float) -> None:
        self.advance()
        self.cmd[self.index[robot_id]] = (v, w)

    def snapshot_at(self, t_ns: int) -> _Snapshot:
        """The newest snapshot taken at or before t_ns (the oldest kept, if none)."""
        for snap in reversed(self.history):
            if snap.t_ns <= t_ns:
                return snap
        return self.history[0]


class SimPoseSource(PoseSourceBase):
    """Mocap-like poses of the simulated robots: ``fleet.sim`` sets noise, latency, loss."""

    def __init__(self, settings, context: AdapterContext):
        super().__init__()
        self._context = context
        self._sim = context.fleet.sim
        self._rng = np.random.default_rng(self._sim.seed)
        self._bodies = [(r.body_key, r.id) for r in context.fleet.robots]
        self._world: SimWorld | None = None
        self._last: PoseFrame | None = None
        self._frames = 0
        self._lost = 0

    def _start(self) -> None:
        self._world = SimWorld.of(self._context)

    def _latest(self) -> PoseFrame:
        world = self._world
        world.advance()
        now = world.clock.now_ns()
        if self._last is not None and self._rng.random() < self._sim.loss:
            self._lost += 1
            return self._last
        snap = world.snapshot_at(now - int(self._sim.latency_s * 1e9))
        pose = snap.pose
        if self._sim.noise_m or self._sim.noise_rad:
            noise = self._rng.normal(0.0, 1.0, pose.shape) * (self._sim.noise_m, self._sim.noise_m, self._sim.noise_rad)
            pose = pose + noise
        bodies = {body: BodyPose(*map(float, pose[world.index[rid]]), True) for body, rid in self._bodies}
        self._frames += 1
        self._last = PoseFrame(bodies, snap.t_ns, now, self._frames, {"simulated": self._sim.latency_s})
        return self._last

    def status(self) -> dict:
        return {"frames": self._frames, "lost": self._lost}


class SimRobotLink(RobotLinkBase):
    """A loopback robot: commands move the simulated world's robot exactly."""

    def __init__(self, robot, settings, context: AdapterContext):
        super().__init__(robot.id)
        self._context = context
        self._world: SimWorld | None = None

    def _connect(self) -> None:
        self._world = SimWorld.of(self._context)

    def _send(self, v: float, w: float) -> None:
        self._world.command(self.robot_id, v, w)

    def _stop(self) -> None:
        if self._world is not None:
            self._world.command(self.robot_id, 0.0, 0.0)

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
            detail="simulated",
        )
