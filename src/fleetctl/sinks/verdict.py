"""The verdict of a run: the measurable claims of control-law.md §7, tick by tick.

:class:`Metrics` is a loop sink; it keeps the per-tick errors and distances and turns
them into a :class:`Verdict`. ``fleetctl replay`` builds the same from a recording.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from fleetctl.control.geometry import inside_hull, pair_indices
from fleetctl.sinks.base import Event, RunInfo, Sink, TickRecord

#: Errors must stay below this after the transient (control-law.md §7), m.
ERROR_TOLERANCE = 1e-3
#: Claims about convergence are judged after this transient, s.
TRANSIENT_S = 10.0




@dataclass
class Claim:
    name: str
    holds: bool
    detail: str


@dataclass
class Verdict:
    """The run's figures and whether each claim holds. ``ok`` when all do."""

    duration_s: float
    ticks: int
    tracking_final: float
    tracking_max_after: float
    formation_final: dict[str, float]
    formation_max_after: dict[str, float]
    containment_final: float
    containment_max_after: float
    followers_inside_at_end: dict[str, bool]
    followers_inside_since: dict[str, float | None]
    min_distance: float
    min_distance_t: float
    min_distance_pair: tuple[str, str]
    max_u: float
    max_v: float
    max_w: float
    saturated_s: dict[str, float]
    saturated_longest_s: dict[str, float]
    lateness_p50_ms: float
    lateness_p99_ms: float
    lateness_max_ms: float
    compute_p50_ms: float
    compute_p99_ms: float
    claims: list[Claim] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(c.holds for c in self.claims)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["ok"] = self.ok
        return out


class Metrics(Sink):
    """Loop sink that gathers the figures of a verdict."""

    def __init__(self, transient_s: float = TRANSIENT_S, bounds: dict[str, float] | None = None):
        self.transient_s = transient_s
        self.bounds = bounds
        self._rows: list[dict] = []
        self._events: list[dict] = []

    def on_event(self, event: Event) -> None:
        self._events.append(event.to_dict())

    def on_start(self, info: RunInfo) -> None:
        self.info = info
        self.ids = info.ids
        self.main = info.roles.index("main_leader")
        self.leaders = [k for k, r in enumerate(info.roles) if r != "follower"]
        self.secondary = [k for k in self.leaders if k != self.main]
        self.followers = [k for k, r in enumerate(info.roles) if r == "follower"]
        self.pairs = np.array(pair_indices(len(info.ids))).T
        self.d = info.fleet.avoidance.d
        self.U = None if self.bounds is None else np.array([self.bounds[i] for i in info.ids])

    def on_tick(self, rec: TickRecord) -> None:
        z, err = rec.front, np.hypot(*(rec.front - rec.target).T)
        dist = rec.distances if len(z) > 1 else np.array([math.inf])
        inside = (
            inside_hull(z[self.followers], z[self.leaders]) if self.followers else np.zeros(0, dtype=bool)
        )
        k = int(np.argmin(dist))
        nu = np.hypot(*rec.nominal.T)
        self._rows.append(
            {
                "t": rec.t,
                "err": err,
                "inside": inside,
                "dmin": float(dist[k]),
                "pair": k,
                "u": float(np.hypot(*rec.u.T).max()),
                "v": float(np.abs(rec.v).max()),
                "w": float(np.abs(rec.w).max()),
                "sat": rec.saturated.copy(),
                "late": rec.lateness_s,
                "compute": rec.compute_s,
                "nu_ok": True if self.U is None else bool(np.all(nu <= self.U + 1e-9)),
            }
        )

    def verdict(self) -> Verdict:
        rows = self._rows
        if not rows:
            raise ValueError("no tick was run")
        t = np.array([r["t"] for r in rows])
        err = np.array([r["err"] for r in rows])
        inside = np.array([r["inside"] for r in rows]).reshape(len(rows), -1)
        dmin = np.array([r["dmin"] for r in rows])
        after = t >= self.transient_s
        if not after.any():
            after = t >= t[-1]
        k = int(np.argmin(dmin))
        pr = self.pairs[rows[k]["pair"]] if len(self.pairs) else (0, 0)
        dt = self.info.period_s
        sat = np.array([r["sat"] for r in rows])
        late = np.array([r["late"] for r in rows]) * 1e3
        comp = np.array([r["compute"] for r in rows]) * 1e3
        ids = self.ids
        v = Verdict(
            duration_s=float(t[-1]),
            ticks=len(rows),
            tracking_final=float(err[-1, self.main]),
            tracking_max_after=float(err[after, self.main].max()),
            formation_final={ids[i]: float(err[-1, i]) for i in self.secondary},
            formation_max_after={ids[i]: float(err[after, i].max()) for i in self.secondary},
            containment_final=float(err[-1, self.followers].max()) if self.followers else 0.0,
            containment_max_after=float(err[after][:, self.followers].max()) if self.followers else 0.0,
            followers_inside_at_end={ids[f]: bool(inside[-1, j]) for j, f in enumerate(self.followers)},
            followers_inside_since={ids[f]: _since(t, inside[:, j]) for j, f in enumerate(self.followers)},
            min_distance=float(dmin[k]),
            min_distance_t=float(t[k]),
            min_distance_pair=(ids[pr[0]], ids[pr[1]]),
            max_u=max(r["u"] for r in rows),
            max_v=max(r["v"] for r in rows),
            max_w=max(r["w"] for r in rows),
            saturated_s={rid: float(sat[:, i].sum() * dt) for i, rid in enumerate(ids)},
            saturated_longest_s={rid: _longest_run(sat[:, i]) * dt for i, rid in enumerate(ids)},
            lateness_p50_ms=float(np.percentile(late, 50)),
            lateness_p99_ms=float(np.percentile(late, 99)),
            lateness_max_ms=float(late.max()),
            compute_p50_ms=float(np.percentile(comp, 50)),
            compute_p99_ms=float(np.percentile(comp, 99)),
        )
        v.events = list(self._events)
        v.claims = self._claims(v, all(r["nu_ok"] for r in rows))
        return v

    def _claims(self, v: Verdict, nu_ok: bool) -> list[Claim]:
        tol, tr = ERROR_TOLERANCE, self.transient_s
        form_after = max(v.formation_max_after.values(), default=0.0)
        form_final = max(v.formation_final.values(), default=0.0)
        since = [s for s in v.followers_inside_since.values()]
        entered = max((s for s in since if s is not None), default=0.0)
        contained = all(v.followers_inside_at_end.values()) and all(s is not None and s < tr for s in since)
        out = [
            Claim(
                "tracking",
                v.tracking_max_after < tol and v.tracking_final < tol,
                f"main leader error {v.tracking_max_after:.2e} m max for t ≥ {tr:g} s, "
                f"{v.tracking_final:.2e} m final (< {tol:g} m)",
            ),
            Claim(
                "formation",
                form_after < tol and form_final < tol,
                f"leader error {form_after:.2e} m max for t ≥ {tr:g} s, {form_final:.2e} m final",
            ),
            Claim(
                "containment",
                contained,
                "every follower inside the leaders' hull at the end, continuously since "
                f"{entered:.2f} s (< {tr:g} s)"
                if contained
                else "a follower is outside the hull at the end or entered it too late: "
                + ", ".join(f"{k} since {s}" for k, s in v.followers_inside_since.items()),
            ),
            Claim(
                "safety",
                v.min_distance >= self.d,
                f"minimum front-point distance {v.min_distance:.4f} m ({'≥' if v.min_distance >= self.d else '<'}"
                f" d = {self.d:g} m) at t = {v.min_distance_t:.2f} s, {v.min_distance_pair[0]}–{v.min_distance_pair[1]}",
            ),
        ]
        if self.U is not None:
            out.append(Claim("bounded controls", nu_ok, "‖ν_i‖ ≤ U_i at every tick" + ("" if nu_ok else ": violated")))
        return out


def _longest_run(flags: np.ndarray) -> int:
    """Length of the longest run of True in ``flags``."""
    best = run = 0
    for f in flags:
        run = run + 1 if f else 0
        best = max(best, run)
    return best


def _since(t: np.ndarray, inside: np.ndarray) -> float | None:
    """Start of the final run of ``inside`` (None if outside at the end)."""
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    return float(t[0]) if len(outside) == 0 else float(t[outside[-1] + 1])
