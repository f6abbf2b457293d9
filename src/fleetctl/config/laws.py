"""The built-in laws as the fleet file names them (entry-point group ``fleetctl.laws``).

Each class binds a law of ``fleetctl.control`` to its settings model and builds it from a
fleet: ``containment`` reads today's sections (``graph``, ``trajectory``, ``formation``,
``gains``, ``avoidance``, ``feedforward``, ``followers``, ``claims``) as its settings;
``consensus`` reads ``law.settings`` and the fleet's ``avoidance``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat

from fleetctl.control.law import ContainmentLaw
from fleetctl.control.laws.base import Claim, ClaimContext, Law
from fleetctl.control.laws.consensus import ConsensusFormation
from fleetctl.errors import LawError


class LawChoice(BaseModel):
    """The fleet file's ``law``: which law runs (entry-point group ``fleetctl.laws``) and its
    own settings, validated by the law's model. Containment's are the fleet's own sections."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: str = "containment"
    settings: dict[str, Any] = Field(default_factory=dict)


class Containment(ContainmentLaw):
    """control-law.md's containment law; its settings are the fleet file's own sections."""

    @classmethod
    def from_fleet(cls, fleet: Any, settings: Any) -> Containment:
        return cls(fleet.law_spec())

    def plan(self, fleet: Any) -> Any:
        return fleet.containment_plan()

    def speed_bounds(self) -> None:
        return None  # the plan's U_r (control-law.md §4.6), which needs the run's horizon

    def claims(self, ctx: ClaimContext) -> list[Claim]:
        return containment_claims(ctx)


def containment_claims(ctx: ClaimContext) -> list[Claim]:
    """Tracking, formation and containment of control-law.md §7."""
    v, c, tr, excused, final = ctx.v, ctx.claims, ctx.transient_s, ctx.excused, ctx.final
    form_after = max(v.formation_max_after.values(), default=0.0)
    form_final = max(v.formation_final.values(), default=0.0)
    since = list(v.followers_inside_since.values())
    entered = max((s for s in since if s is not None), default=0.0)
    contained = all(v.followers_inside_at_end.values()) and all(s is not None and s < tr for s in since)
    cont_tol = c.containment_m
    cont_err = max(v.containment_max_after, ctx.judged(v.containment_final))
    close = cont_tol is None or not v.followers_inside_since or cont_err < cont_tol
    error_note = "" if cont_tol is None or not v.followers_inside_since else (
        f"; error {v.containment_max_after:.2e} m max for t ≥ {tr:g} s, {v.containment_final:.2e} m{final}"
        f" ({'<' if close else '≥'} {cont_tol:g} m)")
    track_ok = v.tracking_max_after < c.tracking_m and ctx.judged(v.tracking_final) < c.tracking_m
    form_ok = form_after < c.formation_m and ctx.judged(form_final) < c.formation_m
    return [
        Claim("tracking", track_ok,
              f"main leader error {v.tracking_max_after:.2e} m max for t ≥ {tr:g} s{excused}, "
              f"{v.tracking_final:.2e} m{final} " + _tolerance(track_ok, c.tracking_m, "tracking_m")),
        Claim("formation", form_ok,
              f"leader error {form_after:.2e} m max for t ≥ {tr:g} s{excused}, {form_final:.2e} m{final} "
              + _tolerance(form_ok, c.formation_m, "formation_m")),
        Claim("containment", contained and close,
              ("every follower inside the leaders' hull at the end, continuously since "
               f"{entered:.2f} s (< {tr:g} s)"
               if contained
               else "a follower is outside the hull at the end or entered it too late: "
               + ", ".join(f"{k} since {s}" for k, s in v.followers_inside_since.items())) + error_note),
    ]


def _tolerance(holds: bool, tol: float, key: str) -> str:
    """What a claim was held to; a failure names the fleet-file key that sets it."""
    return f"(< {tol:g} m)" if holds else f"(not < {tol:g} m, the fleet file's claims.{key})"


class ConsensusSettings(BaseModel):
    """``law.settings`` of the consensus formation."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    k: PositiveFloat = Field(1.0, description="Gain, m/s: ν_i = −k tanh(e_i), so ‖ν_i‖ ≤ √2 k.")
    offsets: dict[str, tuple[float, float]] = Field(description="Formation offset c_i of every robot, m.")
    neighbours: dict[str, list[str]] = Field(
        description="Per robot, whom it listens to; the graph must be undirected (listed both ways) and connected.")
    tolerance_m: PositiveFloat = Field(1e-3, description="The claim: formation error below this after the transient, m.")


class Consensus(ConsensusFormation):
    """The leaderless consensus formation (``fleetctl.control.laws.consensus``)."""

    Settings = ConsensusSettings

    @classmethod
    def from_fleet(cls, fleet: Any, settings: ConsensusSettings) -> Consensus:
        ids = fleet.ids
        offsets = np.array([settings.offsets[rid] for rid in ids], dtype=float)
        edges = [(ids.index(i), ids.index(j)) for i, js in settings.neighbours.items() for j in js]
        return cls(ids, offsets, edges, settings.k, fleet.avoidance.field(), settings.tolerance_m)

    @classmethod
    def problems(cls, fleet: Any, settings: ConsensusSettings) -> list[tuple[tuple, str]]:
        ids, out = fleet.ids, []
        out += [(("offsets",), f"no offset for {rid}") for rid in ids if rid not in settings.offsets]
        out += [(("offsets", rid), f"unknown robot {rid!r}") for rid in settings.offsets if rid not in ids]
        for i, js in settings.neighbours.items():
            if i not in ids:
                out.append((("neighbours", i), f"unknown robot {i!r}"))
            for j in js:
                if j not in ids or j == i:
                    out.append((("neighbours", i), f"{j!r} is not another robot of the fleet"))
                elif i not in settings.neighbours.get(j, []):
                    out.append((("neighbours", j), f"the graph is undirected: {j} must list {i}"))
        if not out and _component(settings.neighbours, ids[0]) != set(ids):
            out.append((("neighbours",), "the graph must connect every robot"))
        return out


def _component(neighbours: dict[str, list[str]], start: str) -> set[str]:
    seen, todo = {start}, [start]
    while todo:
        for j in neighbours.get(todo.pop(), []):
            if j not in seen:
                seen.add(j)
                todo.append(j)
    return seen


class GuardedLaw:
    """A law with its outputs checked each tick, so a NaN or a wrong shape is a
    :class:`~fleetctl.errors.LawError` naming the law, raised before any command of the
    tick is sent (the loop then stops every robot): ``u``, ``nominal`` and the broadcast's
    ``nu`` must be n×2, and finite in every computed row whose own front point and
    neighbours' front points are known. Anything else reads through to the law."""

    def __init__(self, law: Law):
        self.law = law
        self._n = len(law.ids)
        self._shapes = [(self._n, 2)] * 3
        self._needs = [np.array([i, *law.listens_to(i)], dtype=np.intp) for i in range(self._n)]

    def __getattr__(self, name: str) -> Any:
        return getattr(self.law, name)

    def step(self, t: float, heard: Any, sensed: np.ndarray | None = None,
             rows: Sequence[int] | None = None) -> tuple[Any, Any]:
        try:
            out, sent = self.law.step(t, heard, sensed, rows)
        except LawError:
            raise
        except Exception as exc:  # a law's failure must name the law, and stop the robots
            raise LawError(self.law.name, f"step failed at t = {t:.3f} s: {type(exc).__name__}: {exc}") from exc
        self._check(t, heard, out, sent, rows)
        return out, sent

    def _check(self, t: float, heard: Any, out: Any, sent: Any, rows: Sequence[int] | None) -> None:
        shapes = [getattr(getattr(out, "u", None), "shape", None), getattr(getattr(out, "nominal", None), "shape", None),
                  getattr(getattr(sent, "nu", None), "shape", None)]
        if shapes != self._shapes:
            for what, shape in zip(("u", "nominal", "broadcast nu"), shapes):
                if shape != (self._n, 2):
                    raise LawError(self.law.name, f"step returned {what} of shape {shape}, expected ({self._n}, 2)")
        u = out.u if rows is None else out.u[list(rows)]
        if np.isfinite(u).all():
            return
        for i in (range(self._n) if rows is None else rows):
            if not np.isfinite(out.u[i]).all() and np.isfinite(heard.z[self._needs[i]]).all():
                raise LawError(self.law.name,
                               f"step returned a non-finite u for {self.law.ids[i]} at t = {t:.3f} s from known "
                               "positions; no command of this tick was sent, and the robots it computes are stopped")
