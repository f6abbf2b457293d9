"""The containment law with time-varying formation and collision avoidance.

control-law.md §2–§5, as a function of explicit inputs: the time, what every robot
broadcasts (:class:`Broadcast`: front point, fed-forward velocity, heading, turn rate)
and the positions each robot senses within d + w. It keeps no state between ticks.

:meth:`ContainmentLaw.step` evaluates the roles in order (main leader, secondary
leaders, followers) and each stage publishes its broadcast before the next reads it,
as in a fleet where leaders publish first: a secondary leader hears the main leader's
velocity of this tick, a robot that listens to its own role hears last tick's. The
central loop computes every row at once; one robot's agent passes ``rows=[i]`` and the
broadcasts it heard, and the same stages compute its row alone, from its own edges and pairs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleetctl.control.geometry import ClosePairs, close_pairs
from fleetctl.control.graph import Graph
from fleetctl.control.laws.base import Law
from fleetctl.control.reference import (Rotation, TrajectoryPoint, formation_angle, formation_vectors, scale,
                                        trajectory_point)

#: The unstable focus P: eigenvalues 1 ± i, trajectories leave counter-clockwise.
P_FOCUS = np.array([[1.0, -1.0], [1.0, 1.0]])


@dataclass(frozen=True, slots=True)
class Repulsion:
    """The unstable-focus field, active for d < β < d + width (m); gain ε (m/s), cap ρ_max."""

    d: float = 0.2
    epsilon: float = 0.5
    width: float = 0.1
    rho_max: float = 50.0
    enabled: bool = True

    @property
    def radius(self) -> float:
        """The sensing radius d + width, m: robots beyond it neither feel nor exert the field."""
        return self.d + self.width


@dataclass(frozen=True)
class LawSpec:
    """Everything the law needs, fixed for a run.

    trajectory, scaling: the fleet file's ``trajectory`` and ``formation.scaling`` specs.
    k_m, k_f, k_c: tracking, formation and containment gains, m/s.
    measured: neighbours feed forward u_j (repulsion included) instead of ν_j.
    exact: solve the followers' coupled equations each tick (a central option only).
    """

    graph: Graph
    trajectory: Any
    scaling: Any
    rotation: Rotation
    k_m: float
    k_f: float
    k_c: float
    repulsion: Repulsion
    measured: bool = False
    exact: bool = False


@dataclass(frozen=True, slots=True)
class Broadcast:
    """What every robot publishes each tick (rows in fleet order; NaN where unknown).

    z: front point, m; nu: the velocity it feeds forward to its listeners, m/s; theta: its
    heading, rad; w: its last commanded turn rate, rad/s (for ``main_leader_heading``).
    """

    z: np.ndarray
    nu: np.ndarray
    theta: np.ndarray
    w: np.ndarray

    @classmethod
    def silent(cls, n: int) -> Broadcast:
        """Before the first tick: positions unknown, nothing fed forward yet."""
        return cls(np.full((n, 2), np.nan), np.zeros((n, 2)), np.full(n, np.nan), np.zeros(n))

    def heard(self, z: np.ndarray, theta: np.ndarray) -> Broadcast:
        """This broadcast with the positions and headings of the current tick."""
        return Broadcast(z, self.nu, theta, self.w)


@dataclass(frozen=True, slots=True)
class LawOutput:
    """One tick of the law (rows in fleet order; m, m/s).

    target: a leader's desired front point; a follower's containment point (W z_L)_i.
    nominal: ν (attractive plus feed-forward); repulsive: ψ; u = ν + ψ.
    apart: every two sensed robots are farther apart than this, m, by the field's search
    (``geometry.close_pairs``), which found no pair within it; 0: not known.
    pairs: the pairs that search found among the sensed positions (None: no search), so
    that the gate's distance rule, of a smaller radius, need not search again.
    """

    reference: TrajectoryPoint
    target: np.ndarray
    nominal: np.ndarray
    repulsive: np.ndarray
    u: np.ndarray
    apart: float = 0.0
    pairs: ClosePairs | None = None


def rho(beta: np.ndarray, d: float, width: float, rho_max: float) -> np.ndarray:
    """The field's scalar weight: 0 for β ≥ d + width, barrier-like on (d, d + width), capped at ρ_max."""
    outer2, d2 = (d + width) ** 2, d * d
    beta2 = beta * beta
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(beta2 > d2, (outer2 - beta2) / (beta2 - d2), rho_max)
    return np.where(beta >= d + width, 0.0, np.minimum(rho_max, r))


def repulsion(z: np.ndarray, field: Repulsion, active: np.ndarray | None = None) -> np.ndarray:
    """ψ_r = Σ_{s ≠ r, β_rs < d + width} ε ρ(β_rs) P ẑ_rs for every robot (n×2, m/s).

    ``active`` marks the robots whose position is sensed; the others neither feel nor exert it.
    Neighbours are found by the fleet's one search, ``geometry.close_pairs``.
    """
    return repulsion_apart(z, field, active)[0]


def repulsion_apart(z: np.ndarray, field: Repulsion, active: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """:func:`repulsion`, and ``LawOutput.apart``: the field's radius if its search found
    no pair (then no rule needs to search a smaller radius again), else 0."""
    psi, pairs = repulsion_pairs(z, field, active)
    return psi, _apart(pairs)


def _apart(pairs: ClosePairs | None) -> float:
    """``LawOutput.apart`` of a search's pairs."""
    return pairs.radius if pairs is not None and len(pairs.r) == 0 else 0.0


def repulsion_pairs(z: np.ndarray, field: Repulsion,
                    active: np.ndarray | None = None) -> tuple[np.ndarray, ClosePairs | None]:
    """:func:`repulsion`, and the pairs its search found (``LawOutput.pairs``; None: the
    field is off, or there is no pair to search)."""
    psi = np.zeros(z.shape)
    pairs, diff = _search(z, field, active)
    if diff is not None:
        _push_apart(psi, pairs.r, pairs.s, diff, pairs.distance, field)
    return psi, pairs


def repulsion_pairs_of(i: int, z: np.ndarray, field: Repulsion,
                       active: np.ndarray | None = None) -> tuple[np.ndarray, ClosePairs | None]:
    """:func:`repulsion_pairs` for robot i alone: the same pairs (the gate's distance rule
    reads them all) and ψ_i from those that include i (other rows: not meaningful), kept in
    order, so ``np.add.at`` adds i's terms as for the fleet (i as r, then as s)."""
    psi = np.zeros(z.shape)
    pairs, diff = _search(z, field, active)
    if diff is not None:
        mine = ((pairs.r == i) | (pairs.s == i)).nonzero()[0]
        if len(mine):
            _push_apart(psi, pairs.r[mine], pairs.s[mine], diff[mine], pairs.distance[mine], field)
    return psi, pairs


def _search(z: np.ndarray, field: Repulsion,
            active: np.ndarray | None) -> tuple[ClosePairs | None, np.ndarray | None]:
    """The field's neighbour search: its pairs (None: the field is off, or there is no pair
    to search), and z_r − z_s of each (None: no pair found)."""
    if not field.enabled or len(z) < 2:
        return None, None
    r, s = close_pairs(z, field.radius, active)
    if len(r) == 0:
        return ClosePairs(r, s, np.zeros(0), field.radius), None
    diff = _rows(z, r) - _rows(z, s)
    return ClosePairs(r, s, np.hypot(diff[:, 0], diff[:, 1]), field.radius), diff


def _push_apart(psi: np.ndarray, r: np.ndarray, s: np.ndarray, diff: np.ndarray, beta: np.ndarray,
                field: Repulsion) -> None:
    """Adds to ψ the field of pairs (r, s), z_r − z_s = diff, β apart. P's entries are ±1:
    a push is one rounded sum of two exact products, whatever the number of pairs."""
    gain = field.epsilon * rho(beta, field.d, field.width, field.rho_max)
    # ẑ = 0 for coincident points (β = 0) or a NaN coordinate: the bits of nan_to_num(diff / β),
    # as a pair's β is finite, at a quarter of its cost
    unit = np.divide(diff, beta[:, None], out=np.zeros(diff.shape), where=beta[:, None] > 0)
    push = (gain[:, None] * unit) @ P_FOCUS.T  # field on r from s; on s from r it is −push
    np.add.at(psi, r, push)
    np.add.at(psi, s, -push)


def _rows(a: np.ndarray, k: np.ndarray) -> np.ndarray:
    """a[k], the same values, by ``np.take``: ~10× faster on the rows of a 2-D array."""
    return np.take(a, k, axis=0)


class _Sums:
    """Row sums of per-edge values (E×2) grouped by the edges' destinations ``dst``, which are
    all among ``rows``, as (k×2) rows in the order of ``rows``. One bincount over both
    columns (bin 2·row + column) adds each bin's terms in edge order, as a bincount per
    column does, so the sums are the same bits."""

    def __init__(self, dst: np.ndarray, rows: np.ndarray, n: int):
        where = np.full(n, -1, dtype=np.intp)
        where[rows] = np.arange(len(rows))
        self._k = len(rows)
        self._bins = np.ravel(2 * where[dst][:, None] + np.arange(2))

    def __call__(self, values: np.ndarray) -> np.ndarray:
        return np.bincount(self._bins, values.ravel(), minlength=2 * self._k).reshape(self._k, 2)


@dataclass(frozen=True, slots=True)
class _Part:
    """Rows of a stage that a step computes and the edges into them: all (``slice(None)``)
    for the whole stage; one robot's own, in edge order, so that ``sums`` adds its terms as
    the whole stage's does. div: per row, its leader edges or follower weights summed (k×1)."""

    rows: np.ndarray
    edges: np.ndarray | slice
    sums: _Sums
    div: np.ndarray

    def alone(self, i: int, dst: np.ndarray, n: int) -> _Part:
        """This stage's part of its robot i, whose edges' destinations are ``dst``."""
        edges = (dst == i).nonzero()[0]
        k = int((self.rows == i).nonzero()[0][0])
        return _Part(self.rows[k:k + 1], edges, _Sums(dst[edges], self.rows[k:k + 1], n), self.div[k:k + 1])


def _computes(stage: np.ndarray, mine: np.ndarray | None) -> bool:
    """Whether a step for ``mine`` (None: every robot) computes a robot of ``stage``."""
    return mine is None or bool(mine[stage].any())


def _mask(n: int, rows: Sequence[int]) -> np.ndarray:
    out = np.zeros(n, dtype=bool)
    out[list(rows)] = True
    return out


class ContainmentLaw(Law):
    """The law of one fleet. Stateless: every input is an argument of :meth:`step`."""

    name = "containment"

    def __init__(self, spec: LawSpec):
        self.spec = spec
        g = self.graph = spec.graph
        self.ids = tuple(g.ids)
        self.W = g.containment_matrix()
        self._lf, self._lfl = g.containment_laplacian()
        # what every tick reads of the graph, built once
        self._main = np.array([g.main])
        self._secondary = g.secondary
        leader_deg = np.bincount(g.leader_dst, minlength=g.n).astype(float)[:, None]
        follower_deg = np.bincount(g.follower_dst, weights=g.follower_a, minlength=g.n)[g.followers, None]
        self._follower_a = g.follower_a[:, None]
        self._leaders_part = _Part(self._secondary, slice(None), _Sums(g.leader_dst, self._secondary, g.n),
                                   np.where(leader_deg > 0, leader_deg, 1)[self._secondary])
        self._followers_part = _Part(g.followers, slice(None), _Sums(g.follower_dst, g.followers, g.n), follower_deg)
        # each robot's own part of its stage, to step it alone (the main leader's has no edges)
        self._leader_alone = {int(i): self._leaders_part.alone(i, g.leader_dst, g.n) for i in self._secondary}
        self._follower_alone = {int(i): self._followers_part.alone(i, g.follower_dst, g.n) for i in g.followers}

    @property
    def radius(self) -> float:
        return self.spec.repulsion.radius

    def stage(self, i: int) -> int:
        """Main leader 0, secondary leaders 1, followers 2: the order of :meth:`step`."""
        g = self.graph
        return 0 if i == g.main else 1 if i in set(g.secondary.tolist()) else 2

    def listens_to(self, i: int) -> list[int]:
        """Robot i's graph neighbours (and the main leader's heading for a secondary leader)."""
        g = self.graph
        out = set(g.leader_src[g.leader_dst == i].tolist()) | set(g.follower_src[g.follower_dst == i].tolist())
        if i in set(g.secondary.tolist()):
            out.add(int(g.main))
        return sorted(out)

    def complete_target(self, front: np.ndarray, target: np.ndarray) -> np.ndarray:
        """A follower's containment point W z_L needs every leader: from the recorded leaders."""
        g = self.graph
        target[g.followers] = self.W @ front[g.leaders]
        return target

    def formation_at(self, t: float, ref: TrajectoryPoint, theta_n: float = 0.0, w_n: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """c_ji(t), ċ_ji(t) for every leader edge (E×2), given the main leader's heading θ_n
        and turn rate w_n (used by ``rotation: main_leader_heading``)."""
        s, s_dot = scale(self.spec.scaling, t)
        phi, phi_dot = formation_angle(self.spec.rotation, ref, theta_n, w_n)
        return formation_vectors(self.graph.leader_c, s, s_dot, phi, phi_dot)

    def step(
        self, t: float, heard: Broadcast, sensed: np.ndarray | None = None, rows: Sequence[int] | None = None
    ) -> tuple[LawOutput, Broadcast]:
        """The law at time t (s) for ``rows`` (default: every robot).

        heard: each robot's newest broadcast; a computed robot's own row holds its current
            front point and heading.
        sensed: positions each robot senses for avoidance (NaN: not sensed; default ``heard.z``).
        Returns the law's output (meaningful in ``rows``) and the broadcast table with the
        computed rows' new broadcasts. One robot (an agent's row) is computed alone: its
        repulsion from its own pairs, its own stage's edges into it; the same bits.
        """
        spec, z = self.spec, heard.z
        ref = trajectory_point(spec.trajectory, t)
        sensed = z if sensed is None else sensed
        active = ~np.isnan(sensed[:, 0])
        nu, target, sent = np.zeros(z.shape), np.zeros(z.shape), heard.nu.copy()
        # exact couples every follower: only the whole stage solves it
        alone = None if rows is None or len(rows) != 1 or spec.exact else int(rows[0])
        if alone is None:
            psi, pairs = repulsion_pairs(sensed, spec.repulsion, active=active)
            self._stages(t, ref, heard, sent, nu, target, psi, None if rows is None else _mask(self.graph.n, rows))
        else:
            psi, pairs = repulsion_pairs_of(alone, sensed, spec.repulsion, active)
            self._stage_alone(alone, t, ref, heard, sent, nu, target, psi)
        return (LawOutput(ref, target, nu, psi, nu + psi, _apart(pairs), pairs),
                Broadcast(z, sent, heard.theta, heard.w))

    def _stages(self, t: float, ref: TrajectoryPoint, heard: Broadcast, sent: np.ndarray, nu: np.ndarray,
                target: np.ndarray, psi: np.ndarray, mine: np.ndarray | None) -> None:
        """The stages in order, each publishing the rows of ``mine`` (None: all) it computed."""
        g = self.graph
        self._main_leader(ref, heard.z, nu, target)
        self._publish(sent, nu, psi, self._main, mine)
        # a stage none of ``rows`` is in is skipped: it would publish nothing, and a later
        # stage reads the broadcasts heard of its robots, not their rows of this step
        if len(g.leader_dst) and _computes(self._secondary, mine):
            self._secondary_leaders(t, ref, heard, sent, nu, target, self._leaders_part)
            self._publish(sent, nu, psi, self._secondary, mine)
        if len(g.followers) and _computes(g.followers, mine):
            self._followers(heard.z, nu, target, sent, mine, self._followers_part)
            self._publish(sent, nu, psi, g.followers, mine)

    def _stage_alone(self, i: int, t: float, ref: TrajectoryPoint, heard: Broadcast, sent: np.ndarray,
                     nu: np.ndarray, target: np.ndarray, psi: np.ndarray) -> None:
        """Robot i's own stage, for i alone; it publishes i's row."""
        if i in self._leader_alone:
            part = self._leader_alone[i]
            self._secondary_leaders(t, ref, heard, sent, nu, target, part)
        elif i in self._follower_alone:
            part = self._follower_alone[i]
            self._followers(heard.z, nu, target, sent, None, part)
        else:
            part = None
            self._main_leader(ref, heard.z, nu, target)
        self._publish(sent, nu, psi, self._main if part is None else part.rows, None)

    def _publish(self, sent: np.ndarray, nu: np.ndarray, psi: np.ndarray, k: np.ndarray,
                 mine: np.ndarray | None) -> None:
        """Rows ``k`` that this step computes (``mine``; None: all) broadcast ν (or u = ν + ψ
        with measured feed-forward)."""
        if mine is not None:
            k = k[mine[k]]
        sent[k] = _rows(nu, k) + (_rows(psi, k) if self.spec.measured else 0.0)

    def _main_leader(self, ref: TrajectoryPoint, z: np.ndarray, nu: np.ndarray, target: np.ndarray) -> None:
        m = self._main
        nu[m] = ref.v - self.spec.k_m * np.tanh(z[m] - ref.p)
        target[m] = ref.p

    def _secondary_leaders(self, t: float, ref: TrajectoryPoint, heard: Broadcast, sent: np.ndarray,
                           nu: np.ndarray, target: np.ndarray, part: _Part) -> None:
        g, k_f, z = self.graph, self.spec.k_f, heard.z
        # every edge's vectors, even for one robot: a matmul's bits may depend on its shape
        c, c_dot = self.formation_at(t, ref, float(heard.theta[g.main]), float(heard.w[g.main]))
        e = part.edges
        dst, src = g.leader_dst[e], g.leader_src[e]
        goal = _rows(z, src) + c[e]
        terms = _rows(sent, src) + c_dot[e] - k_f * np.tanh(_rows(z, dst) - goal)
        nu[part.rows] = part.sums(terms) / part.div
        target[part.rows] = part.sums(goal) / part.div

    def _followers(self, z: np.ndarray, nu: np.ndarray, target: np.ndarray, sent: np.ndarray,
                   mine: np.ndarray | None, part: _Part) -> None:
        g, k_c = self.graph, self.spec.k_c
        e = part.edges
        dst, src, a = g.follower_dst[e], g.follower_src[e], self._follower_a[e]
        err = part.sums(a * (_rows(z, dst) - _rows(z, src)))
        if self.spec.exact:
            if mine is not None and not mine[g.followers].all():
                raise ValueError("followers: exact couples every follower; it cannot run for one robot")
            # (L_F ⊗ I) ν_F = −(L_FL ⊗ I) b_L − k_c tanh(e_F), all at this tick.
            rhs = -self._lfl @ sent[g.leaders] - k_c * np.tanh(err)
            nu[g.followers] = np.linalg.solve(self._lf, rhs)
        else:
            fed = part.sums(a * _rows(sent, src))
            nu[part.rows] = (fed - k_c * np.tanh(err)) / part.div
        # every follower's, even for one robot: a matmul's bits may depend on its shape
        target[g.followers] = self.W @ z[g.leaders]
