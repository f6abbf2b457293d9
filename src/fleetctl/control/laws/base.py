"""What a control law is to the runtime: the interface every law implements.

A law is a stateless function of explicit inputs, vectorised over rows:

    step(t, heard, sensed, rows) -> (LawOutput, Broadcast)

``heard`` is each robot's newest broadcast (a computed row's own front point and heading
are this tick's), ``sensed`` the positions sensed for avoidance (NaN: not sensed), ``rows``
the robots computed (None: all). The output's ``u`` is the front-point velocity (m/s); the
runtime maps it to (v, w), limits it, gates it and sends it, whatever the law.

Beyond ``step`` a law says who it listens to (:meth:`Law.listens_to`, for an agent's
hearing), in which order robots publish (:meth:`Law.stage`), its sensing radius, which
broadcast fields it reads, and optionally its a-priori speed bounds (for the agents' and
the replay's staleness and jump checks, and the bounded-controls claim), its claims (for
the verdict) and its plan (for ``fleetctl check``). The runtime wraps every law it builds in
``fleetctl.config.laws.GuardedLaw``, which checks each step's outputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

#: The fields of a broadcast (``control.law.Broadcast``): front point, fed-forward
#: velocity, heading, turn rate. A law names the ones its step reads.
BROADCAST_FIELDS = ("z", "nu", "theta", "w")


@dataclass
class Claim:
    """One claim of a verdict: its name, whether it holds, and the figures behind it."""

    name: str
    holds: bool
    detail: str


@dataclass(frozen=True)
class ClaimContext:
    """What a law's claims are judged from: the verdict's figures ``v`` (per-robot errors
    ‖z_i − target_i‖, final and max after the transient), the transient (s), the fleet's
    ``claims`` tolerances, and how holds excused part of the run (``excused``: a note;
    ``final_in_recovery``: the final errors are shown, not judged)."""

    v: Any
    transient_s: float
    claims: Any
    excused: str
    final_in_recovery: bool

    def judged(self, final_error: float) -> float:
        """A final error as judged: none (0) when the run ended recovering from a hold."""
        return 0.0 if self.final_in_recovery else final_error

    @property
    def final(self) -> str:
        return " final (in recovery from a hold: not judged)" if self.final_in_recovery else " final"


class Law:
    """Base of every law. Subclasses set ``name`` and ``ids`` and implement :meth:`step`,
    :meth:`listens_to` and ``radius``; the rest has defaults a simple law keeps."""

    #: The name the law is registered under (entry-point group ``fleetctl.laws``).
    name: str = "law"
    #: Robot ids in fleet order: the rows of every array.
    ids: tuple[str, ...] = ()
    #: The broadcast fields the step reads of its neighbours.
    broadcasts: tuple[str, ...] = BROADCAST_FIELDS
    #: The fleet file's ``law.settings`` model (a pydantic model), or None: no settings.
    Settings: Any = None

    @classmethod
    def from_fleet(cls, fleet: Any, settings: Any) -> Law:
        """The law of ``fleet`` with its validated ``settings``."""
        raise NotImplementedError

    @classmethod
    def problems(cls, fleet: Any, settings: Any) -> list[tuple[tuple, str]]:
        """What the settings model cannot see (robot ids, graph shape): (key path under
        ``law.settings``, message) pairs; none by default."""
        return []

    @property
    def radius(self) -> float:
        """The sensing radius, m: robots farther away are not sensed."""
        raise NotImplementedError

    def step(self, t: float, heard: Any, sensed: np.ndarray | None = None,
             rows: Sequence[int] | None = None) -> tuple[Any, Any]:
        raise NotImplementedError

    def listens_to(self, i: int) -> list[int]:
        """Whose broadcasts robot i's step reads."""
        raise NotImplementedError

    def stage(self, i: int) -> int:
        """Robot i publishes after every robot of a lower stage (0: all at once)."""
        return 0

    def complete_target(self, front: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Targets of a distributed run's rows from the whole fleet's recorded front points,
        where one robot's agent cannot know them; by default the agents' own."""
        return target

    def speed_bounds(self) -> dict[str, float] | None:
        """A-priori bound on each robot's ‖ν‖, m/s (None: the law gives none)."""
        return None

    def claims(self, ctx: ClaimContext) -> list[Claim]:
        """The law's own claims (the verdict adds safety and bounded controls)."""
        return []

    def plan(self, fleet: Any) -> Any:
        """What ``fleetctl check`` prints (a ``control.analysis.Plan``), or None: the
        runtime's default, the a-priori bounds alone and no conditions."""
        return None
