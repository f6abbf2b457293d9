"""The virtual-structure law: robot i tracks its slot s_i(t) = m(t) + c_i, where m(t) is
the fleet file's ``trajectory`` and c_i the robot's offset in ``law.settings.offsets``:

    ν_i = ṁ(t) − k tanh(z_i − m(t) − c_i)          u_i = ν_i + ψ_i

ψ is fleetctl's unstable-focus field (the fleet's ``avoidance`` section), so every pair
stays at least d apart. With ψ = 0 the slot error e_i = z_i − s_i obeys ė_i = −k tanh(e_i):
each component decays monotonically, exponentially at rate k once small. That is the
law's claim: every slot error below ``tolerance_m`` after ``claims.transient_s`` and at the
end. Bound: ‖ν_i‖ ≤ max ‖ṁ‖ + √2 k. No robot listens to another: each needs only its own
pose and m(t), and senses the others for avoidance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat

from fleetctl.control.law import Broadcast, LawOutput, repulsion_apart
from fleetctl.control.laws import Claim, ClaimContext, Law
from fleetctl.control.reference import trajectory_point


class Settings(BaseModel):
    """``law.settings`` of a virtual-structure fleet."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    k: PositiveFloat = Field(1.0, description="Gain, m/s.")
    offsets: dict[str, tuple[float, float]] = Field(description="Slot c_i of every robot around m(t), m.")
    tolerance_m: PositiveFloat = Field(1e-3, description="The claim's bound on every slot error, m.")


class VirtualStructure(Law):
    """Robots ``ids`` track ``trajectory`` + ``offsets`` (n×2, m) with gain ``k`` (m/s)."""

    name = "virtual_structure"
    broadcasts = ()  # it reads nothing of its neighbours
    Settings = Settings

    def __init__(self, ids, offsets, trajectory, k, field, tolerance_m, m_dot_max):
        self.ids, self.offsets, self.trajectory = tuple(ids), np.asarray(offsets, dtype=float), trajectory
        self.k, self.field, self.tolerance_m, self.m_dot_max = k, field, tolerance_m, m_dot_max

    @classmethod
    def from_fleet(cls, fleet, settings: Settings) -> VirtualStructure:
        offsets = [settings.offsets[rid] for rid in fleet.ids]
        lap = getattr(fleet.trajectory, "period", None) or fleet.duration_s or 60.0
        m_dot = max(float(np.hypot(*trajectory_point(fleet.trajectory, t).v)) for t in np.arange(0.0, lap, 0.05))
        return cls(fleet.ids, offsets, fleet.trajectory, settings.k, fleet.avoidance.field(), settings.tolerance_m, m_dot)

    @classmethod
    def problems(cls, fleet, settings: Settings) -> list[tuple[tuple, str]]:
        out = [(("offsets",), f"no slot for {rid}") for rid in fleet.ids if rid not in settings.offsets]
        out += [(("offsets", rid), f"unknown robot {rid!r}") for rid in settings.offsets if rid not in fleet.ids]
        if fleet.trajectory is None:
            out.append(((), "the slots move along the fleet's trajectory: give a trajectory section"))
        return out

    @property
    def radius(self) -> float:
        return self.field.radius

    def listens_to(self, i: int) -> list[int]:
        return []

    def step(self, t: float, heard: Broadcast, sensed=None, rows: Sequence[int] | None = None):
        z = heard.z
        ref = trajectory_point(self.trajectory, t)
        sensed = z if sensed is None else sensed
        psi, apart = repulsion_apart(sensed, self.field, active=~np.isnan(sensed[:, 0]))
        slots = ref.p + self.offsets
        nu = ref.v - self.k * np.tanh(z - slots)
        sent = heard.nu.copy()
        computed = slice(None) if rows is None else list(rows)
        sent[computed] = nu[computed]
        return LawOutput(ref, slots, nu, psi, nu + psi, apart), Broadcast(z, sent, heard.theta, heard.w)

    def complete_target(self, front, target):
        return target  # a slot needs only m(t): every agent knows its own

    def speed_bounds(self) -> dict[str, float]:
        return {rid: self.m_dot_max + math.sqrt(2.0) * self.k for rid in self.ids}

    def claims(self, ctx: ClaimContext) -> list[Claim]:
        v, tol = ctx.v, self.tolerance_m
        after = max(v.formation_max_after.values(), default=0.0)
        final = max(v.formation_final.values(), default=0.0)
        ok = after < tol and ctx.judged(final) < tol
        return [Claim("slots", ok, f"every slot error {after:.2e} m max for t ≥ {ctx.transient_s:g} s{ctx.excused}, "
                                   f"{final:.2e} m{ctx.final} ({'<' if ok else 'not <'} {tol:g} m)")]
