"""A leaderless consensus formation with the containment law's collision avoidance.

Every robot i knows its formation offset c_i and listens to the positions of its
neighbours N_i in an undirected, connected graph (a_ij = a_ji = 1):

    e_i = Σ_{j∈N_i} ((z_i − z_j) − (c_i − c_j))
    ν_i = −k tanh(e_i)                         (componentwise; ‖ν_i‖ ≤ √2 k)
    u_i = ν_i + ψ_i                            (ψ: the unstable-focus field, control-law.md §5)

Claim (the standard consensus-based formation result, e.g. Ren & Beard, "Distributed
Consensus in Multi-vehicle Cooperative Control", 2008, ch. 7; with saturation as in
control-law.md §4): with ψ = 0, V = ½ Σ_i e_iᵀ (z_i − c_i) = ½ (z − c)ᵀ(L ⊗ I)(z − c) has
V̇ = −k Σ_i e_iᵀ tanh(e_i) ≤ 0, zero only at e = 0, where a connected graph gives
z_i − c_i equal for all i: the formation is reached up to a translation, and the
formation error ‖(z_i − z̄) − (c_i − c̄)‖ (z̄, c̄: the means) decays to zero. ψ acts only
while a pair is inside its activation annulus, a transient when every desired distance
‖c_i − c_j‖ exceeds d + w. No robot tracks anything: the formation settles where the
robots' start and the avoidance put it.

The broadcast is the runtime's (front point, ν, heading, turn rate); this law reads only
its neighbours' front points.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from fleetctl.control.analysis import Condition, Plan
from fleetctl.control.geometry import pairwise_distances
from fleetctl.control.law import Broadcast, LawOutput, Repulsion, repulsion_apart
from fleetctl.control.laws.base import Claim, ClaimContext, Law
from fleetctl.control.reference import TrajectoryPoint


class ConsensusFormation(Law):
    """The consensus formation of robots ``ids`` with offsets ``offsets`` (n×2, m), edges
    ``edges`` (pairs of indices, each undirected edge once), gain ``k`` (m/s), the field
    ``field`` and the claim's tolerance ``tolerance_m`` (m)."""

    name = "consensus"
    broadcasts = ("z",)

    def __init__(self, ids: Sequence[str], offsets: np.ndarray, edges: Sequence[tuple[int, int]], k: float,
                 field: Repulsion, tolerance_m: float):
        self.ids = tuple(ids)
        self.offsets = np.asarray(offsets, dtype=float)
        pairs = np.array(sorted({(min(a, b), max(a, b)) for a, b in edges}), dtype=np.intp).reshape(-1, 2)
        # both directions of every edge: destination i, source j
        self._dst = np.concatenate([pairs[:, 0], pairs[:, 1]])
        self._src = np.concatenate([pairs[:, 1], pairs[:, 0]])
        self.k, self.field, self.tolerance_m = float(k), field, float(tolerance_m)
        self._centre = self.offsets - self.offsets.mean(axis=0)

    @property
    def radius(self) -> float:
        return self.field.radius

    def listens_to(self, i: int) -> list[int]:
        return sorted(set(self._src[self._dst == i].tolist()))

    def step(self, t: float, heard: Broadcast, sensed: np.ndarray | None = None,
             rows: Sequence[int] | None = None) -> tuple[LawOutput, Broadcast]:
        z, c, n = heard.z, self.offsets, len(self.ids)
        sensed = z if sensed is None else sensed
        psi, apart = repulsion_apart(sensed, self.field, active=~np.isnan(sensed[:, 0]))
        diff = (z[self._dst] - z[self._src]) - (c[self._dst] - c[self._src])
        e = np.zeros((n, 2))
        np.add.at(e, self._dst, diff)
        nu = -self.k * np.tanh(e)
        sent = heard.nu.copy()
        computed = slice(None) if rows is None else list(rows)
        sent[computed] = nu[computed]
        target = self.complete_target(z, np.zeros((n, 2)))
        centre = np.nanmean(z, axis=0) if np.isfinite(z).any() else np.zeros(2)
        ref = TrajectoryPoint(centre, np.zeros(2), np.zeros(2))
        return LawOutput(ref, target, nu, psi, nu + psi, apart), Broadcast(z, sent, heard.theta, heard.w)

    def complete_target(self, front: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Robot i's place in the formation: z̄ + c_i − c̄, z̄ the mean of the known front points."""
        known = np.isfinite(front).all(axis=1)
        if known.all():
            target[:] = front.mean(axis=0) + self._centre
        elif known.any():
            target[:] = front[known].mean(axis=0) - self.offsets[known].mean(axis=0) + self.offsets
        else:
            target[:] = math.nan
        return target

    def speed_bounds(self) -> dict[str, float]:
        """‖ν_i‖ ≤ √2 k: each component of tanh is below 1."""
        return {rid: math.sqrt(2.0) * self.k for rid in self.ids}

    def plan(self, fleet: object) -> Plan:
        """The desired configuration's closest pair and the conditions of the claim: a
        connected graph, and every desired distance beyond the field's annulus (C1)."""
        n = len(self.ids)
        delta = float(pairwise_distances(self.offsets).min()) if n > 1 else math.inf
        p = Plan(np.zeros((0, 0)), np.zeros(0), delta, 0.0, 0.0, self.speed_bounds())
        outer = self.field.d + self.field.width
        p.conditions.append(Condition("C1 convergence", outer < delta,
                                      f"d + w = {outer:.4f} m {'<' if outer < delta else '≥'} δ_min = {delta:.4f} m"
                                      " (closest pair of the offsets)"))
        lam2 = float(np.sort(np.linalg.eigvalsh(self._laplacian()))[1]) if n > 1 else 0.0
        p.conditions.append(Condition("connected graph", lam2 > 1e-9,
                                      f"λ₂(L) = {lam2:.4f}: the error decays at least like e^(−k λ₂ t) near the formation"))
        return p

    def _laplacian(self) -> np.ndarray:
        n = len(self.ids)
        lap = np.zeros((n, n))
        np.add.at(lap, (self._dst, self._src), -1.0)
        lap[np.diag_indices(n)] = np.bincount(self._dst, minlength=n)
        return lap

    def claims(self, ctx: ClaimContext) -> list[Claim]:
        """Formation: every robot's error below ``tolerance_m`` after the transient and at the end."""
        v, tol = ctx.v, self.tolerance_m
        after = max(v.formation_max_after.values(), default=0.0)
        final = max(v.formation_final.values(), default=0.0)
        ok = after < tol and ctx.judged(final) < tol
        return [Claim("formation", ok,
                      f"every robot's error ‖(z_i − z̄) − (c_i − c̄)‖ {after:.2e} m max for t ≥ {ctx.transient_s:g} s"
                      f"{ctx.excused}, {final:.2e} m{ctx.final} ({'<' if ok else 'not <'} {tol:g} m"
                      f"{'' if ok else ', the law settings tolerance_m'})")]
