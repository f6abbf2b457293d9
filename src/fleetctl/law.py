"""The containment law with time-varying formation and collision avoidance.

control-law.md §2–§5, vectorised over the fleet. Each robot's term uses only what its
formation-graph neighbours broadcast and, for avoidance, the robots within its sensing
radius d + w. Followers (and secondary leaders listening to secondary leaders) use the
velocity their neighbours broadcast at the previous tick, as a decentralized fleet would;
``followers: exact`` solves the followers' coupled equations once per tick instead.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from fleetctl.config import Avoidance, Fleet
from fleetctl.graph import Graph, compile_graph
from fleetctl.reference import TrajectoryPoint, formation_angle, formation_vectors, scale, trajectory_point

#: The unstable focus P: eigenvalues 1 ± i, trajectories leave counter-clockwise.
P_FOCUS = np.array([[1.0, -1.0], [1.0, 1.0]])


@dataclass(frozen=True, slots=True)
class LawOutput:
    """One tick of the law for the whole fleet (rows in fleet order; m, m/s).

    target: a leader's desired front point; a follower's containment point (W z_L)_i.
    nominal: ν (attractive plus feed-forward); repulsive: ψ; u = ν + ψ.
    """

    reference: TrajectoryPoint
    target: np.ndarray
    nominal: np.ndarray
    repulsive: np.ndarray
    u: np.ndarray


def rho(beta: np.ndarray, d: float, w: float, rho_max: float) -> np.ndarray:
    """The field's scalar weight: 0 for β ≥ d + w, barrier-like on (d, d+w), capped at ρ_max."""
    outer2, d2 = (d + w) ** 2, d * d
    beta2 = beta * beta
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(beta2 > d2, (outer2 - beta2) / (beta2 - d2), rho_max)
    return np.where(beta >= d + w, 0.0, np.minimum(rho_max, r))


def repulsion(z: np.ndarray, avoid: Avoidance, active: np.ndarray | None = None) -> np.ndarray:
    """ψ_r = Σ_{s ≠ r, β_rs < d + w} ε ρ(β_rs) P ẑ_rs for every robot (n×2, m/s).

    ``active`` marks robots whose pose is known; the others neither feel nor exert it.
    """
    psi = np.zeros_like(z)
    if not avoid.enabled or len(z) < 2:
        return psi
    idx = np.arange(len(z)) if active is None else np.flatnonzero(active)
    pairs = cKDTree(z[idx]).query_pairs(avoid.d + avoid.w, output_type="ndarray")
    if len(pairs) == 0:
        return psi
    r, s = idx[pairs[:, 0]], idx[pairs[:, 1]]
    diff = z[r] - z[s]
    beta = np.hypot(diff[:, 0], diff[:, 1])
    gain = avoid.epsilon * rho(beta, avoid.d, avoid.w, avoid.rho_max)
    with np.errstate(divide="ignore", invalid="ignore"):
        unit = np.nan_to_num(diff / beta[:, None])
    push = (gain[:, None] * unit) @ P_FOCUS.T  # field on r from s; on s from r it is −push
    np.add.at(psi, r, push)
    np.add.at(psi, s, -push)
    return psi


@functools.lru_cache(maxsize=8)
def pair_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(r, s) of every pair r < s of n robots, in ``np.triu_indices`` order (built once per n)."""
    return np.triu_indices(n, 1)


def pairwise_distances(z: np.ndarray) -> np.ndarray:
    """‖z_r − z_s‖ for r < s, in ``pair_indices`` order. scipy's pdist above a few dozen
    robots, where its C loop wins; below that its call overhead dominates (measured)."""
    if len(z) > 24:
        return pdist(z)
    r, s = pair_indices(len(z))
    d = z[r] - z[s]
    return np.hypot(d[:, 0], d[:, 1])


def _sum_by(dst: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Row sums of ``values`` (E×2) grouped by ``dst`` into an (n×2) array."""
    return np.stack(
        [np.bincount(dst, values[:, 0], minlength=n), np.bincount(dst, values[:, 1], minlength=n)], axis=-1
    )


class ContainmentLaw:
    """The law for one fleet. Call :meth:`compute` once per tick, in time order."""

    def __init__(self, fleet: Fleet):
        self.fleet = fleet
        self.graph: Graph = compile_graph(fleet)
        g = self.graph
        self.W = g.containment_matrix()
        self._lf, self._lfl = g.containment_laplacian()
        self._leader_deg = np.bincount(g.leader_dst, minlength=g.n).astype(float)
        self._follower_deg = np.bincount(g.follower_dst, weights=g.follower_a, minlength=g.n)
        self._broadcast = np.zeros((g.n, 2))  # what every robot broadcast last tick
        self._w_main = 0.0
        self.measured = fleet.feedforward == "measured"
        self.exact = fleet.followers == "exact"

    def formation_at(self, t: float, ref: TrajectoryPoint, theta_n: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """c_ji(t), ċ_ji(t) for every leader edge (E×2)."""
        f = self.fleet.formation
        s, s_dot = scale(f.scaling, t)
        phi, phi_dot = formation_angle(f, ref, theta_n, self._w_main)
        return formation_vectors(self.graph.leader_c, s, s_dot, phi, phi_dot)

    def compute(self, t: float, z: np.ndarray, theta: np.ndarray, active: np.ndarray | None = None) -> LawOutput:
        """The law at time t (s) for front points z (n×2, m) and headings θ (rad)."""
        g, gains = self.graph, self.fleet.gains
        ref = trajectory_point(self.fleet.trajectory, t)
        nu = np.zeros_like(z)
        target = np.zeros_like(z)
        psi = repulsion(z, self.fleet.avoidance, active)
        sent = self._broadcast.copy()  # last tick's broadcasts, as neighbours hold them

        m = g.main
        nu[m] = ref.v - gains.k_m * np.tanh(z[m] - ref.p)
        target[m] = ref.p
        sent[m] = nu[m] + (psi[m] if self.measured else 0.0)

        if len(g.leader_dst):
            c, c_dot = self.formation_at(t, ref, float(theta[m]))
            dst, src = g.leader_dst, g.leader_src
            goal = z[src] + c
            terms = sent[src] + c_dot - gains.k_f * np.tanh(z[dst] - goal)
            deg = self._leader_deg[:, None]
            sec = g.secondary
            nu[sec] = (_sum_by(dst, terms, g.n) / np.where(deg > 0, deg, 1))[sec]
            target[sec] = (_sum_by(dst, goal, g.n) / np.where(deg > 0, deg, 1))[sec]
            sent[sec] = nu[sec] + (psi[sec] if self.measured else 0.0)

        if len(g.followers):
            self._followers(z, nu, psi, sent)
            target[g.followers] = self.W @ z[g.leaders]

        self._broadcast = sent
        return LawOutput(ref, target, nu, psi, nu + psi)

    def _followers(self, z: np.ndarray, nu: np.ndarray, psi: np.ndarray, sent: np.ndarray) -> None:
        g, k_c = self.graph, self.fleet.gains.k_c
        dst, src, a = g.follower_dst, g.follower_src, g.follower_a[:, None]
        e = _sum_by(dst, a * (z[dst] - z[src]), g.n)[g.followers]
        if self.exact:
            # (L_F ⊗ I) ν_F = −(L_FL ⊗ I) b_L − k_c tanh(e_F), all at this tick.
            rhs = -self._lfl @ sent[g.leaders] - k_c * np.tanh(e)
            nu[g.followers] = np.linalg.solve(self._lf, rhs)
        else:
            fed = _sum_by(dst, a * sent[src], g.n)[g.followers]
            nu[g.followers] = (fed - k_c * np.tanh(e)) / self._follower_deg[g.followers, None]
        sent[g.followers] = nu[g.followers] + (psi[g.followers] if self.measured else 0.0)

    def note_main_turn_rate(self, w: float) -> None:
        """The main leader's commanded turn rate, for ``rotation: main_leader_heading``."""
        self._w_main = float(w)
