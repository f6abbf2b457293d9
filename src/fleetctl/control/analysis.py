"""A fleet's plan before it runs: W, the desired configuration, the a-priori velocity
bounds and the conditions C1–C5 of control-law.md §4.6 and §5.3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleetctl.control.geometry import pairwise_distances
from fleetctl.control.law import ContainmentLaw, LawSpec
from fleetctl.control.reference import Rotation, scale, trajectory_point

#: C4: at most six agents fit in an activation disc when d + w < d / (2 sin(π/7)).
C4_FACTOR = 1 / (2 * math.sin(math.pi / 7))


@dataclass(frozen=True)
class Condition:
    name: str
    holds: bool
    detail: str


@dataclass(frozen=True)
class Plan:
    """What ``fleetctl check`` prints and what the verdict checks against."""

    W: np.ndarray
    row_sums: np.ndarray
    delta_min: float
    delta_min_t: float
    m_dot_max: float
    bounds: dict[str, float]  # U_r per robot id, m/s
    conditions: list[Condition] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # how a figure is read, for the operator

    @property
    def w_valid(self) -> bool:
        return bool(np.all(self.W >= -1e-12) and np.allclose(self.row_sums, 1.0, atol=1e-12))


def desired_configuration(law: ContainmentLaw, t: float) -> np.ndarray:
    """z*(t): main leader on m(t), leaders at their formation offsets, followers at W z_L*."""
    g = law.graph
    ref = trajectory_point(law.spec.trajectory, t)
    z = np.full((g.n, 2), np.nan)
    z[g.main] = ref.p
    c, _ = law.formation_at(t, ref, ref.heading)
    # Place each secondary leader from an already placed neighbour (the vectors are consistent).
    for _ in range(len(g.leaders)):
        for e, (i, j) in enumerate(zip(g.leader_dst, g.leader_src)):
            if np.isnan(z[i, 0]) and not np.isnan(z[j, 0]):
                z[i] = z[j] + c[e]
    if len(g.followers):
        z[g.followers] = law.W @ z[g.leaders]
    return z


@dataclass(frozen=True)
class PlanInputs:
    """What the plan needs beyond the law: the horizon (s), the control rate (Hz), the
    start front points (n×2 m, None if some robot has none), and the main leader's
    turn-rate limit (rad/s, None: none) and front-point distance l (m)."""

    horizon_s: float
    rate_hz: float
    start_fronts: np.ndarray | None
    main_w_max: float | None
    main_l: float


def plan(spec: LawSpec, inputs: PlanInputs, samples_hz: float = 20.0) -> Plan:
    """Evaluate the plan over the horizon, sampled at ``samples_hz``."""
    law = ContainmentLaw(spec)
    g = law.graph
    ts = np.arange(0.0, inputs.horizon_s + 1e-9, 1.0 / samples_hz)
    delta, delta_t, m_dot, c_dot = math.inf, 0.0, 0.0, np.zeros(len(g.leader_dst))
    for t in ts:
        ref = trajectory_point(spec.trajectory, t)
        m_dot = max(m_dot, float(np.hypot(*ref.v)))
        if len(g.leader_dst):
            _, cd = law.formation_at(t, ref, ref.heading)
            c_dot = np.maximum(c_dot, np.hypot(cd[:, 0], cd[:, 1]))
        dmin = float(pairwise_distances(desired_configuration(law, t)).min()) if g.n > 1 else math.inf
        if dmin < delta:
            delta, delta_t = dmin, float(t)
    if spec.rotation is Rotation.main_leader_heading and len(g.leader_dst):
        c_dot = _c_dot_main_heading(spec, ts, _main_turn_bound(spec, inputs, m_dot))
    bounds = _velocity_bounds(spec, m_dot, c_dot)
    W = law.W
    result = Plan(W, W.sum(axis=1), delta, delta_t, m_dot, bounds)
    result.conditions.extend(_conditions(spec, inputs, result))
    if len(g.followers):
        u = sorted(bounds.values(), reverse=True)
        result.notes.append(
            "follower bounds: largest leader U + √2 k_c / (fewest leader neighbours), per follower "
            f"(U_r + U_s = {u[0] + u[1]:.2f} m/s); control-law.md's lab4 figure takes 2 · max U "
            f"= {2 * u[0]:.2f} m/s instead")
    return result


def _main_turn_bound(spec: LawSpec, inputs: PlanInputs, m_dot: float) -> float:
    """A bound on the main leader's turn rate |w_n|, rad/s: its limit, or ‖u_n‖ / l with
    ‖u_n‖ ≤ U_n + √2 ε ρ_max (n − 1) (every other robot inside its annulus)."""
    if inputs.main_w_max is not None:
        return inputs.main_w_max
    f = spec.repulsion
    u_n = m_dot + math.sqrt(2.0) * spec.k_m + math.sqrt(2.0) * f.epsilon * f.rho_max * (spec.graph.n - 1)
    return u_n / inputs.main_l


def _c_dot_main_heading(spec: LawSpec, ts: np.ndarray, w_bound: float) -> np.ndarray:
    """max_t ‖ċ_ji‖ ≤ (|ṡ| + s |φ̇|) ‖c_ji‖ when the formation turns with the main leader's
    heading (φ̇ = w_n, bounded by ``w_bound``)."""
    norms = np.hypot(spec.graph.leader_c[:, 0], spec.graph.leader_c[:, 1])
    worst = max(abs(sd) + s * w_bound for s, sd in (scale(spec.scaling, t) for t in ts))
    return worst * norms


def _velocity_bounds(spec: LawSpec, m_dot: float, c_dot: np.ndarray) -> dict[str, float]:
    """U_r of §4.6: a-priori bounds on ‖ν_r‖ with tanh saturation and nominal feed-forward.

    A follower's bound is the largest leader bound plus √2 k_c over its fewest leader
    neighbours (the §4.6 reading that sums U over one follower's leaders; control-law.md's
    lab4 figure, 12.24, takes twice the largest U instead)."""
    g, k = spec.graph, spec
    r2 = math.sqrt(2.0)
    U = np.zeros(g.n)
    U[g.main] = m_dot + r2 * k.k_m
    # ν_i averages its neighbours' terms U_j + ‖ċ_ji‖ + √2 k_f: a bound once every U_j is
    # known, so sweep outward from the main leader (a leader left on a cycle stays ∞).
    known = {g.main}
    for _ in range(len(g.leaders)):
        for i in g.secondary:
            edges = np.flatnonzero(g.leader_dst == i)
            if i not in known and all(g.leader_src[e] in known for e in edges):
                U[i] = max(U[g.leader_src[e]] + c_dot[e] for e in edges) + r2 * k.k_f
                known.add(int(i))
    U[[i for i in g.secondary if int(i) not in known]] = math.inf
    if len(g.followers):
        leader_set = set(g.leaders.tolist())
        n_leaders = np.zeros(g.n)
        for i, j in zip(g.follower_dst, g.follower_src):
            n_leaders[i] += j in leader_set
        fewest = n_leaders[g.followers].min()
        u_f = U[g.leaders].max() + (r2 * k.k_c / fewest if fewest > 0 else math.inf)
        U[g.followers] = u_f
    return {rid: float(U[i]) for i, rid in enumerate(g.ids)}


def _beta_star(d: float, w: float, q: float) -> float:
    return math.sqrt(((d + w) ** 2 + q * d * d) / (1 + q))


def _conditions(spec: LawSpec, inputs: PlanInputs, p: Plan) -> list[Condition]:
    """C1–C5 of control-law.md §5.3, with U_r + U_s the two largest a-priori bounds."""
    a = spec.repulsion
    top = sorted(p.bounds.values(), reverse=True)
    pair = top[0] + top[1] if len(top) > 1 else top[0]
    return [_c1(a, p), _c2(a, pair), _c3(a, pair), _c4(a), _c5(a, pair, inputs)]


def _c1(a, p: Plan) -> Condition:
    outer = a.d + a.width
    return Condition("C1 convergence", outer < p.delta_min,
                     f"d + w = {outer:.4f} m {'<' if outer < p.delta_min else '≥'} δ_min = {p.delta_min:.4f} m"
                     f" (at t = {p.delta_min_t:.2f} s)")


def _c2(a, pair: float) -> Condition:
    ok = 2 * a.epsilon * a.rho_max > pair
    beta = f"; β* = {_beta_star(a.d, a.width, pair / (2 * a.epsilon)):.4f} m" if ok else ""
    return Condition("C2 two agents", ok,
                     f"2 ε ρ_max = {2 * a.epsilon * a.rho_max:.2f} {'>' if ok else '≤'} U_r + U_s = {pair:.2f} m/s{beta}")


def _c3(a, pair: float) -> Condition:
    d, w, eps = a.d, a.width, a.epsilon
    one_sided = (2 - math.sqrt(2)) * eps
    ok = w < d and eps * a.rho_max > pair and one_sided * a.rho_max > pair
    betas = (f"; collinear β* = {_beta_star(d, w, pair / eps):.4f} m, "
             f"one-sided β* = {_beta_star(d, w, pair / one_sided):.4f} m") if ok else ""
    return Condition("C3 three agents", ok,
                     f"w = {w:.3f} {'<' if w < d else '≥'} d = {d:.3f}; ε ρ_max = {eps * a.rho_max:.2f}, "
                     f"(2−√2) ε ρ_max = {one_sided * a.rho_max:.2f} vs U_r + U_s = {pair:.2f}{betas}")


def _c4(a) -> Condition:
    c4_w = a.d * (C4_FACTOR - 1)
    ok = a.width < c4_w
    return Condition("C4 six neighbours", ok,
                     f"w = {a.width:.4f} m {'<' if ok else '≥'} {c4_w:.4f} m (= 0.152 d): "
                     + ("at most 6 agents in any activation disc" if ok else "crowd bound not established"))


def _c5(a, pair: float, inputs: PlanInputs) -> Condition:
    d, w = a.d, a.width
    step = pair / inputs.rate_hz
    c2 = 2 * a.epsilon * a.rho_max > pair
    margin = (_beta_star(d, w, pair / (2 * a.epsilon)) if c2 else d) - d
    fronts = inputs.start_fronts
    start = None if fronts is None or len(fronts) < 2 else float(pairwise_distances(fronts).min())
    spread = start is not None and start >= d + w
    return Condition("C5 sampling", step < margin or spread,
                     f"a-priori step (U_r + U_s) Δt = {step:.4f} m vs margin β* − d = {margin:.4f} m; "
                     + ("no complete start poses" if start is None else f"closest start pair {start:.4f} m")
                     + f" {'≥' if spread else '<'} d + w")
