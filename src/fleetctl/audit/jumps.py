"""No robot in two places: a recorded pose farther from the robot's previous one than its
speed allows in the time between them.

A frame of the wrong body, a recorder mixing two sources, a pose swapped between ticks:
each shows as a robot that moved faster than anything could move it. Per robot,
:class:`JumpCheck` compares each recorded wheel-axis point and front point with the
previous usable one and flags a displacement larger than

    speed bound × elapsed time + tolerance

It streams over the ticks as the verdict does: a few numbers per robot, whatever the run's length.

- Elapsed time: the longer of the time between the two poses' captures (``now_ns`` less
  ``pose_age_s``: a starved host reads frames unevenly) and between the ticks that first
  recorded them (``now_ns``: a late tick reads a newer pose), so that a wrong stamp on
  either side cannot make a robot leap. A value recorded again unchanged is the same
  measurement held (a lost frame), so the next one is compared over the whole time.
- Rows recorded as missing (a NaN pose, or ``pose_valid`` false) are skipped: the next
  usable pose is compared over the whole time since the last one.
- Speed bound, the smallest of those that hold: the robot's limits (the axis moves at
  |v| ≤ v_max, the front point at ‖u‖ ≤ √(v_max² + (l w_max)²)); the law's a-priori bound
  on ‖u‖ = ‖ν + ψ‖, U_i + √2 ε ρ_max (n − 1) (every other robot in the annulus, as
  ``control.analysis`` bounds ψ); and, when the recorded commands drove the robots (not a
  run on a recording's poses), ``COMMAND_MARGIN`` × the largest ‖u‖ recorded for the robot
  so far (|v| ≤ ‖u‖ as well): what moved it. With ρ_max = 50 the law's bound allows metres
  a tick; the commands are the bound that catches a 2 m jump at 100 Hz.
- Tolerance: ``FLOOR_M``, plus ``NOISE_SIGMAS`` σ of a dry run's simulated noise (the front
  point's with l σ_θ of heading noise).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from fleetctl.records import RunInfo, TickRecord
from fleetctl.sinks.base import Sink
from fleetctl.sinks.verdict import Claim

#: The claim a recording with a jump fails.
CLAIM = "no robot in two places"
#: Tolerance floor, m: a lab's mocap noise (sub-millimetre), a rigid body's pivot offset as
#: the robot turns, the link's 1 mm/s rounding; far below a body swapped or a pose mixed up.
FLOOR_M = 0.01
#: A dry run's noise allowed, in σ: two samples differ by more with probability e^-25.
NOISE_SIGMAS = 10.0
#: The largest ‖u‖ so far bounds the speed with this margin: a wheel's speed control
#: overshooting, mocap frames sampled unevenly against the ticks.
COMMAND_MARGIN = 1.5
POINTS = ("axis", "front")


@dataclass(frozen=True)
class RobotJumps:
    """One robot's jumps: the ticks with one, and the largest (m, at ``t`` s, of ``point``)
    with its bound, ``bound_m`` = ``speed_m_s`` × ``elapsed_s`` + ``tolerance_m``."""

    ticks: int
    largest_m: float
    t: float
    point: str
    bound_m: float
    speed_m_s: float
    elapsed_s: float
    tolerance_m: float

    def __str__(self) -> str:
        return (f"{self.ticks} tick{'s' if self.ticks != 1 else ''}, largest {self.largest_m:.3f} m ({self.point}) "
                f"at t = {self.t:.2f} s (bound {self.bound_m:.3f} m = {self.speed_m_s:.2f} m/s × "
                f"{self.elapsed_s:.3f} s + {self.tolerance_m * 100:.1f} cm)")


@dataclass
class Jumps:
    """The check's result: the robots with a jump, and the tolerance per point (m)."""

    robots: dict[str, RobotJumps] = field(default_factory=dict)
    tolerance_m: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.robots

    def none_found(self) -> str:
        tol = max(self.tolerance_m.values(), default=FLOOR_M)
        return (f"none found (no wheel axis or front point farther from its previous pose than its speed "
                f"allows, tolerance {tol * 100:.1f} cm)")

    def claim(self) -> Claim:
        detail = "; ".join(f"{rid} {j}" for rid, j in self.robots.items()) if self.robots else self.none_found()
        return Claim(CLAIM, self.ok, detail)

    def to_dict(self) -> dict:
        return {"ok": self.ok, "tolerance_m": dict(self.tolerance_m),
                "robots": {rid: asdict(j) for rid, j in self.robots.items()}}


class JumpCheck(Sink):
    """Streams over the ticks (see the module); ``bounds``: the law's U_i per robot id
    (the fleet's plan if not given). Memory: arrays over the fleet only."""

    needs_distances = False

    def __init__(self, bounds: dict[str, float] | None = None):
        self._bounds = bounds

    def on_start(self, info: RunInfo) -> None:
        fleet, n = info.fleet, len(info.ids)
        l = np.array([fleet.limit(fleet.robot(rid), "l") for rid in info.ids], dtype=float)
        self.ids = info.ids
        self.fixed = fleet.speed_bounds(info.ids, self._bounds)  # 2×n: axis, front
        self.by_commands = info.pose_source != "replay"  # open loop on a recording: its poses are another run's
        self.u_max = np.zeros(n)
        sim = fleet.sim
        sigma = np.zeros((2, n))  # a lab's mocap noise is within the floor
        if info.dry_run:
            sigma[0], sigma[1] = sim.noise_m, np.hypot(sim.noise_m, l * sim.noise_rad)
        self.tol = FLOOR_M + NOISE_SIGMAS * sigma  # m, 2×n: axis, front
        self.last = np.full((2, n, 2), math.nan)  # previous usable value of each point
        self.read_ns = np.zeros((2, n), dtype=np.int64)  # start of the tick that first recorded it
        self.captured_ns = np.zeros((2, n), dtype=np.int64)  # its capture (the tick's start if unknown)
        self.ticks = np.zeros(n, dtype=np.int64)
        self.largest = np.full(n, -math.inf)
        self.at = [None] * n  # (t, point, bound, speed, elapsed, tolerance) of each robot's largest jump

    def on_tick(self, rec: TickRecord) -> None:
        np.fmax(self.u_max, np.hypot(*rec.u.T), out=self.u_max)
        speed = np.minimum(self.fixed, COMMAND_MARGIN * self.u_max) if self.by_commands else self.fixed
        points = np.stack([rec.pose[:, :2], rec.front])
        usable = np.asarray(rec.pose_valid, dtype=bool) & np.isfinite(points).all(axis=-1)
        new = usable & (points != self.last).any(axis=-1)  # unchanged: the same measurement held
        dist = np.hypot(*np.moveaxis(points - self.last, -1, 0))
        age = np.asarray(rec.pose_age_s, dtype=float)
        age = np.where(np.isfinite(age), age, 0.0)  # unknown: captured as it was read
        captured = np.broadcast_to(rec.now_ns - np.round(age * 1e9).astype(np.int64), new.shape)
        elapsed = np.maximum(captured - self.captured_ns, rec.now_ns - self.read_ns) * 1e-9
        with np.errstate(invalid="ignore"):  # an unbounded speed over no time: nothing to judge
            bound = speed * elapsed + self.tol
        jump = new & (dist > bound)  # a first value has no previous one: its distance is NaN
        self.last[new], self.read_ns[new], self.captured_ns[new] = points[new], rec.now_ns, captured[new]
        if jump.any():
            self._count(rec.t, jump, dist, bound, speed, elapsed)

    def _count(self, t: float, jump, dist, bound, speed, elapsed) -> None:
        size = np.where(jump, dist, -math.inf)
        for i in np.flatnonzero(jump.any(axis=0)):
            p = int(np.argmax(size[:, i]))
            self.ticks[i] += 1
            if size[p, i] > self.largest[i]:
                self.largest[i] = size[p, i]
                self.at[i] = (float(t), POINTS[p], float(bound[p, i]), float(speed[p, i]), float(elapsed[p, i]),
                              float(self.tol[p, i]))

    def result(self) -> Jumps:
        robots = {rid: RobotJumps(int(self.ticks[i]), float(self.largest[i]), *self.at[i])
                  for i, rid in enumerate(self.ids) if self.ticks[i]}
        return Jumps(robots, {p: float(self.tol[k].max()) for k, p in enumerate(POINTS)})

