"""The fleet file's pydantic models. Units are SI; vectors are ``[x, y]`` in metres."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PositiveFloat,
    field_validator,
    model_validator,
)

from fleetctl.config.laws import GuardedLaw, LawChoice
from fleetctl.control.analysis import Plan, PlanInputs, plan
from fleetctl.control.graph import Graph, Role, compile_graph
from fleetctl.control.kinematics import front_point
from fleetctl.control.law import LawSpec, Repulsion
from fleetctl.control.reference import Rotation
from fleetctl.registry import law_settings, load_law

Vec2 = tuple[float, float]
NonNegFloat = Annotated[float, Field(ge=0)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Robot(_Model):
    """One robot of the fleet."""

    id: str = Field(description="Unique name, e.g. R1.")
    role: Role = Field(Role.agent, description="The containment law's role; other laws may leave it out (agent).")
    body: str | None = Field(None, description="Pose-source body (name or id); defaults to id.")
    link: str = Field("loop://", description="Robot-link URL: /dev/ttyUSB0, socket://host:8101, loop://.")
    l: PositiveFloat | None = Field(None, description="Front-point distance, m (default: fleet's).")
    v_max: PositiveFloat | None = Field(None, description="Speed limit, m/s (default: fleet's).")
    w_max: PositiveFloat | None = Field(None, description="Turn-rate limit, rad/s (default: fleet's).")

    @field_validator("body", mode="before")
    @classmethod
    def _body_as_text(cls, value: Any) -> Any:
        return str(value) if isinstance(value, int) else value

    @property
    def body_key(self) -> str:
        return self.body if self.body is not None else self.id


class Limits(_Model):
    """Fleet-wide defaults for robots that do not set their own."""

    l: PositiveFloat = Field(0.15, description="Front-point distance, m.")
    v_max: PositiveFloat | None = Field(None, description="m/s; none = unlimited.")
    w_max: PositiveFloat | None = Field(None, description="rad/s; none = unlimited.")


class Lemniscate(_Model):
    """Lemniscate of Gerono: m(t) = c + [a sin ωτ, b sin ωτ cos ωτ], τ = t − start_time."""

    kind: Literal["lemniscate"]
    center: Vec2 = (0.0, 0.0)
    a: PositiveFloat
    b: PositiveFloat
    period: PositiveFloat = Field(description="Lap time T, s (ω = 2π/T).")
    start_time: float = 0.0


class Circle(_Model):
    """Circle of the given radius, counter-clockwise, starting at angle ``phase``."""

    kind: Literal["circle"]
    center: Vec2 = (0.0, 0.0)
    radius: PositiveFloat
    period: PositiveFloat
    phase: float = 0.0
    start_time: float = 0.0


class Line(_Model):
    """Straight line from ``start`` along ``direction`` at ``speed``."""

    kind: Literal["line"]
    start: Vec2 = (0.0, 0.0)
    direction: Vec2 = (1.0, 0.0)
    speed: PositiveFloat
    start_time: float = 0.0

    @field_validator("direction")
    @classmethod
    def _nonzero(cls, value: Vec2) -> Vec2:
        if math.hypot(*value) == 0:
            raise ValueError("direction must be a non-zero vector")
        return value


Trajectory = Annotated[Lemniscate | Circle | Line, Field(discriminator="kind")]


class ConstantScale(_Model):
    kind: Literal["constant"]
    value: PositiveFloat = 1.0


class CosineScale(_Model):
    """s(t) = 1 + amplitude (1 − cos(2π t / period))."""

    kind: Literal["cosine"]
    amplitude: NonNegFloat
    period: PositiveFloat


class PiecewiseLinearScale(_Model):
    """s(t) interpolated between (t, s) points, held constant outside them."""

    kind: Literal["piecewise_linear"]
    points: list[tuple[float, PositiveFloat]] = Field(min_length=1)

    @field_validator("points")
    @classmethod
    def _increasing(cls, points: list[tuple[float, float]]) -> list[tuple[float, float]]:
        times = [t for t, _ in points]
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("times must be strictly increasing")
        return points


Scaling = Annotated[ConstantScale | CosineScale | PiecewiseLinearScale, Field(discriminator="kind")]


class Formation(_Model):
    rotation: Rotation = Rotation.trajectory_heading
    scaling: Scaling = ConstantScale(kind="constant")


class Gains(_Model):
    k_m: PositiveFloat = Field(description="Main leader tracking gain, m/s.")
    k_f: PositiveFloat = Field(description="Secondary leader formation gain, m/s.")
    k_c: PositiveFloat = Field(description="Follower containment gain, m/s.")


class Avoidance(_Model):
    """Unstable-focus repulsive field, active for d < β < d + w."""

    # The file keeps the article's name ``w``; the code says ``width`` (w is a turn rate).
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    enabled: bool = True
    d: PositiveFloat = Field(0.2, description="Safety distance between front points, m.")
    epsilon: PositiveFloat = Field(0.5, description="Field gain ε, m/s.")
    width: PositiveFloat = Field(0.1, alias="w", description="Width w of the activation annulus, m.")
    rho_max: PositiveFloat = Field(50.0, description="Cap of the scalar weight ρ.")

    def field(self) -> Repulsion:
        return Repulsion(d=self.d, epsilon=self.epsilon, width=self.width, rho_max=self.rho_max, enabled=self.enabled)


Policy = Literal["continue", "hold_all", "stop_all"]


class Geofence(_Model):
    """The arena: a box (``min``, ``max``) or a convex ``polygon``, shrunk by ``margin``."""

    min: Vec2 | None = None
    max: Vec2 | None = None
    polygon: list[Vec2] | None = None
    margin: NonNegFloat = Field(0.1, description="m kept from the bounds.")
    lookahead_s: NonNegFloat = Field(0.2, description="A robot whose front point would leave within this time is stopped, s.")

    @field_validator("polygon")
    @classmethod
    def _open_ring(cls, polygon: list[Vec2] | None) -> list[Vec2] | None:
        if polygon and len(polygon) > 1 and polygon[0] == polygon[-1]:
            return polygon[:-1]  # a closed ring: the last point repeats the first
        return polygon

    @model_validator(mode="after")
    def _one_shape(self) -> Geofence:
        box = self.min is not None and self.max is not None
        if box == (self.polygon is not None) or (self.min is None) != (self.max is None):
            raise ValueError("give either min and max (a box) or polygon")
        if self.polygon is not None and len(self.polygon) < 3:
            raise ValueError("a polygon needs at least 3 points")
        return self


class Preflight(_Model):
    """The simulation a real run makes first, from the poses measured at start."""

    enabled: bool = True
    duration_s: PositiveFloat | None = Field(None, description="s simulated (default: the run's duration).")
    max_saturation_s: PositiveFloat = Field(5.0, description="Longest tolerated continuous saturation of a robot, s.")


class Safety(_Model):
    """The safety gate between the law and the links. Policies say what the *other*
    robots do: ``continue``; ``hold_all`` (all commanded to zero while it lasts);
    ``stop_all`` (all stopped and the run ends)."""

    pose_timeout_s: PositiveFloat = Field(0.2, description="A pose older than this (or untracked) stops its robot, s.")
    pose_resume_s: NonNegFloat = Field(0.5, description="Fresh-pose time before a stale robot resumes, s.")
    on_stale_pose: Policy = "continue"
    hard_distance_m: PositiveFloat | None = Field(
        None, description="Measured front-point distance that e-stops a pair, m (default 0.75 d)."
    )
    on_hard_distance: Literal["pair", "all"] = "pair"
    distance_lookahead_s: NonNegFloat = Field(
        0.3, description="E-stop a pair whose distance would fall below the hard limit within this time, s."
    )
    geofence: Geofence | None = None
    on_link_lost: Policy = "hold_all"
    link_resume: Literal["operator", "auto"] = Field("operator", description="How a reconnected robot resumes.")
    link_resume_s: NonNegFloat = Field(2.0, description="With auto: healthy time before resuming, s.")
    overrun_s: PositiveFloat = Field(0.05, description="Lateness that counts as an overrun, s.")
    overrun_ticks: int = Field(10, ge=1, description="Consecutive overruns that hold all.")
    overrun_release_s: NonNegFloat = Field(1.0, description="On-time running before an overrun hold ends, s.")
    battery_warn_v: PositiveFloat | None = Field(11.5, description="Battery warning, V.")
    battery_stop_v: PositiveFloat | None = Field(11.0, description="Battery that stops the robot, V.")
    stop_on_stall: bool = Field(True, description="A stalled wheel stops its robot for the rest of the run.")
    preflight: Preflight = Preflight()


class Telemetry(_Model):
    """Zenoh telemetry: state and events out, operator commands in, under one prefix."""

    enabled: bool = False
    prefix: str | None = Field(None, description="Key-expression prefix (default fleetctl/<fleet name>).")
    listen: list[str] = Field(default_factory=list, description='Zenoh endpoints to listen on, e.g. "tcp/127.0.0.1:7447".')
    connect: list[str] = Field(default_factory=list, description="Zenoh endpoints to connect to.")
    scouting: bool = Field(False, description="Multicast scouting (off: only the endpoints above).")
    state_rate_hz: PositiveFloat = Field(10.0, description="Rate of <prefix>/state messages, Hz.")
    zenoh_config: str | None = Field(
        None, description="A Zenoh JSON5 config file (TLS, user/password, access control); the keys above override "
                          "its mode, scouting and, when given, its endpoints.")
    neighbour_timeout_s: PositiveFloat = Field(
        0.1, description="Distributed runs: how old a neighbour's broadcast may be before the agent holds, s.")
    watchdog_s: PositiveFloat = Field(
        2.0, description="Distributed dry runs: the simulated robot stops when its commands stop for this long, s.")


class Claims(_Model):
    """Tolerances of the verdict's claims (control-law.md §7). The defaults are the
    article's simulation grade; a lab sets what its mocap noise, latency and command rate
    allow (config/lab4.yaml). The safety claim is always the fleet's d."""

    transient_s: NonNegFloat = Field(10.0, description="Convergence is judged from this time on, s.")
    tracking_m: PositiveFloat = Field(1e-3, description="Main leader's tracking error after the transient and at the end, m.")
    formation_m: PositiveFloat = Field(1e-3, description="Each secondary leader's formation error, same times, m.")
    containment_m: PositiveFloat | None = Field(
        None, description="Followers' containment error ‖z_F − (W⊗I)z_L‖, same times, m (none: only the hull is judged).")
    recovery_s: NonNegFloat | None = Field(
        None, description="After a safety stop or hold of any robot, convergence is judged again only this long "
        "after it ends, s (none: a hold's errors count; the hold is in the event table either way).")


class Adapter(_Model):
    """Which adapter to use and its own settings (validated by the adapter's model)."""

    kind: str = "sim"
    settings: dict[str, Any] = Field(default_factory=dict)


class InitialPose(_Model):
    """A simulated robot's start: its front point or its wheel-axis point, and heading."""

    front: Vec2 | None = None
    axis: Vec2 | None = None
    theta: float = 0.0

    @model_validator(mode="after")
    def _one_point(self) -> InitialPose:
        if (self.front is None) == (self.axis is None):
            raise ValueError("give exactly one of 'front' or 'axis'")
        return self


class Sim(_Model):
    """The simulated pose source and robots: start poses and mocap imperfections."""

    initial: dict[str, InitialPose] = Field(default_factory=dict)
    noise_m: NonNegFloat = Field(0.0, description="Std. dev. of position noise, m.")
    noise_rad: NonNegFloat = Field(0.0, description="Std. dev. of heading noise, rad.")
    latency_s: NonNegFloat = Field(0.0, description="Mocap latency, s.")
    loss: float = Field(0.0, ge=0.0, lt=1.0, description="Probability a frame is lost.")
    seed: int = 0


class Fleet(_Model):
    """A whole fleet file."""

    version: Literal[1] = 1
    name: str
    rate_hz: PositiveFloat = Field(100.0, description="Control loop rate, Hz; with pacing: frames, the mocap's "
                                   "frame rate (the simulated mocap streams at it; timeouts are sized by it).")
    pacing: Literal["fixed", "frames"] = Field(
        "fixed", description="fixed: a tick every 1/rate_hz s. frames: a tick as each new pose frame arrives (the "
        "newest), at most max_rate_hz a second, and at least every safety.pose_timeout_s (holding on stale poses). "
        "Central runs only.")
    max_rate_hz: PositiveFloat = Field(360.0, description="With pacing: frames, the most ticks a second, Hz.")
    duration_s: PositiveFloat | None = Field(None, description="Default run length, s.")
    limits: Limits = Limits()
    robots: list[Robot] = Field(min_length=1)
    law: LawChoice = LawChoice()
    # the containment law's settings (required by it, unused by other laws)
    graph: dict[str, list[str] | dict[str, Vec2 | PositiveFloat]] = Field(
        default_factory=dict,
        description="Per robot, the neighbours it listens to: a leader maps its neighbour to "
        "the formation vector c_ji (m, trajectory frame); a follower lists its neighbours "
        "(weight 1) or maps them to weights."
    )
    trajectory: Trajectory | None = None
    formation: Formation = Formation()
    gains: Gains | None = None
    avoidance: Avoidance = Avoidance()
    safety: Safety = Safety()
    telemetry: Telemetry = Telemetry()
    feedforward: Literal["nominal", "measured"] = "nominal"
    followers: Literal["decentralized", "exact"] = "decentralized"
    pose_source: Adapter = Adapter()
    robot_link: Adapter = Adapter()
    sim: Sim = Sim()
    claims: Claims = Claims()

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(r.id for r in self.robots)

    def compiled_graph(self) -> Graph:
        return compile_graph(self.ids, [r.role for r in self.robots], self.graph)

    def law_spec(self) -> LawSpec:
        """The law's fixed inputs for this fleet."""
        g = self.gains
        return LawSpec(
            graph=self.compiled_graph(), trajectory=self.trajectory, scaling=self.formation.scaling,
            rotation=self.formation.rotation, k_m=g.k_m, k_f=g.k_f, k_c=g.k_c, repulsion=self.avoidance.field(),
            measured=self.feedforward == "measured", exact=self.followers == "exact",
        )

    def speed_bounds(self, ids, law_bounds: dict[str, float] | None = None) -> np.ndarray:
        """Each robot's largest speed a priori, m/s, 2×n (wheel axis, front point): within its
        limits |v| ≤ v_max and ‖u‖ ≤ √(v_max² + (l w_max)²), and never more than the law's
        bound on ‖ν‖ (``law_bounds``, default ``plan().bounds``) plus the repulsion's largest
        push, √2 ε ρ_max from each other robot in the annulus."""
        robots = [self.robot(rid) for rid in ids]
        l, v_max, w_max = (np.array([self.limit(r, k) or math.inf for r in robots], dtype=float)
                           for k in ("l", "v_max", "w_max"))
        law = law_bounds if law_bounds is not None else self.plan().bounds
        a = self.avoidance
        push = math.sqrt(2.0) * a.epsilon * a.rho_max * (len(robots) - 1) if a.enabled else 0.0
        return np.minimum(np.stack([v_max, np.hypot(v_max, l * w_max)]), np.array([law[rid] for rid in ids]) + push)

    def build_law(self):
        """This fleet's law, found by name in ``fleetctl.laws``, its outputs checked each tick."""
        law_cls = load_law(self.law.kind)
        return GuardedLaw(law_cls.from_fleet(self, law_settings(law_cls, self.law.settings)))

    def plan(self) -> Plan:
        """The law's plan: for containment W, δ_min, the bounds U and C1–C5; another law's own
        (by default its a-priori bounds alone)."""
        if self.law.kind == "containment":
            return self.containment_plan()
        law = self.build_law()
        bounds = law.speed_bounds() or {rid: math.inf for rid in self.ids}
        return law.plan(self) or Plan(np.zeros((0, 0)), np.zeros(0), math.nan, math.nan, 0.0, dict(bounds))

    def containment_plan(self) -> Plan:
        """W, δ_min, the velocity bounds and C1–C5 over the run's horizon (one lap at least)."""
        periods = [getattr(self.trajectory, "period", 0.0), getattr(self.formation.scaling, "period", 0.0)]
        horizon = max([self.duration_s or 0.0, *periods]) or 60.0
        fronts = None
        if all(r.id in self.sim.initial for r in self.robots):
            poses = np.array([self.start_pose(r.id) for r in self.robots])
            l = np.array([self.limit(r, "l") for r in self.robots])
            fronts = front_point(poses[:, 0], poses[:, 1], poses[:, 2], l)
        main = next(r for r in self.robots if r.role is Role.main_leader)
        inputs = PlanInputs(horizon, self.rate_hz, fronts, self.limit(main, "w_max"), self.limit(main, "l"))
        return plan(self.law_spec(), inputs)

    def robot(self, robot_id: str) -> Robot:
        return next(r for r in self.robots if r.id == robot_id)

    def start_pose(self, robot_id: str) -> tuple[float, float, float]:
        """The wheel-axis pose (x m, y m, θ rad) a robot starts at in ``sim.initial``."""
        start = self.sim.initial[robot_id]
        if start.axis is not None:
            return (*start.axis, start.theta)
        l = self.limit(self.robot(robot_id), "l")
        return start.front[0] - l * math.cos(start.theta), start.front[1] - l * math.sin(start.theta), start.theta

    def limit(self, robot: Robot, name: str) -> float | None:
        """A robot's own limit ``l``, ``v_max`` or ``w_max``, else the fleet's."""
        own = getattr(robot, name)
        return own if own is not None else getattr(self.limits, name)
