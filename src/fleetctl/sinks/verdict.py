"""The verdict of a run: the measurable claims of control-law.md §7, tick by tick.

:class:`Metrics` is a loop sink; it keeps the per-tick errors and distances and turns
them into a :class:`Verdict`. ``fleetctl replay`` builds the same from a recording.
The law judges its own claims (``Law.claims``) from the verdict's figures; safety
(distance ≥ d) and bounded controls (where the law gives bounds) are judged here, for
every law.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from fleetctl.control.geometry import inside_hull, pair_indices
from fleetctl.control.laws.base import Claim, ClaimContext
from fleetctl.records import Event, RunInfo, TickRecord
from fleetctl.sinks.base import Sink

#: The article's simulation-grade tolerance (control-law.md §7), m: the default of
#: ``claims.tracking_m`` and ``claims.formation_m``.
ERROR_TOLERANCE = 1e-3


class Quantiles:
    """Streaming percentiles of non-negative values in bounded memory: a histogram of
    logarithmic bins 1 % wide from 1 ns up (zero has its own bin), so a percentile is
    within 1 % of the exact one; the maximum is exact. 2,400 counters, whatever the run's length."""

    _LO, _RATIO, _BINS = 1e-9, 1.01, 2400  # 1 ns · 1.01^2400 ≈ 2e1 s

    def __init__(self) -> None:
        self.counts = np.zeros(self._BINS + 1, dtype=np.int64)  # [0]: exactly zero
        self.n = 0
        self.max = 0.0
        self._log_ratio = math.log(self._RATIO)

    def add(self, x: float) -> None:
        self.n += 1
        self.max = max(self.max, x)
        if x <= 0.0:
            self.counts[0] += 1
            return
        k = int(math.log(max(x, self._LO) / self._LO) / self._log_ratio) + 1
        self.counts[min(k, self._BINS)] += 1

    def percentile(self, q: float) -> float:
        """The ``q`` percentile (0–100): the geometric middle of its bin, capped by the maximum."""
        if self.n == 0:
            return math.nan
        rank = q / 100.0 * (self.n - 1)
        k = int(np.searchsorted(np.cumsum(self.counts), rank, side="right"))
        if k == 0:
            return 0.0
        return min(self.max, self._LO * self._RATIO ** (k - 0.5))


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
    holds: int = 0  # episodes with a robot stopped or the fleet held
    recovery_excused_s: float = 0.0  # s after the transient not judged: recovering from a hold
    final_in_recovery: bool = False  # the run ended while recovering from a hold: its final errors are not judged

    @property
    def ok(self) -> bool:
        return all(c.holds for c in self.claims)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["ok"] = self.ok
        for key in ("tracking_final", "tracking_max_after"):  # NaN: a law without a main leader
            if math.isnan(out[key]):
                out[key] = None
        return out


class Metrics(Sink):
    """Loop sink that gathers the figures of a verdict as the run goes: running extrema,
    sums and the start of each follower's current stay in the hull, so its memory does not
    grow with the run (the events aside). Lateness and compute percentiles come from
    :class:`Quantiles` (within 1 %). ``claims`` (a ``Claims`` model) defaults to the fleet's."""

    def __init__(self, transient_s: float | None = None, bounds: dict[str, float] | None = None, claims=None):
        self._transient_arg = transient_s
        self._claims_arg = claims
        self.bounds = bounds
        self._events: list[dict] = []

    def on_event(self, event: Event) -> None:
        self._events.append(event.to_dict())

    def on_start(self, info: RunInfo) -> None:
        self.info = info
        self.ids = info.ids
        # without a main leader (a law without roles) every robot's error is a formation error
        self.main = info.roles.index("main_leader") if "main_leader" in info.roles else None
        self.leaders = [k for k, r in enumerate(info.roles) if r in ("main_leader", "leader")]
        self.secondary = [k for k, r in enumerate(info.roles) if r in ("leader", "agent")]
        self.law = info.fleet.build_law()
        self.followers = [k for k, r in enumerate(info.roles) if r == "follower"]
        self.pairs = np.array(pair_indices(len(info.ids))).T
        self.d = info.fleet.avoidance.d
        self.claims = self._claims_arg if self._claims_arg is not None else info.fleet.claims
        self.transient_s = self._transient_arg if self._transient_arg is not None else self.claims.transient_s
        self.U = None if self.bounds is None else np.array([self.bounds[i] for i in info.ids])
        n, nf = len(info.ids), len(self.followers)
        self.ticks = 0
        self.t_last = math.nan
        self.err_last = np.full(n, math.nan)
        self.err_max_after = np.full(n, -math.inf)  # over ticks with t ≥ transient
        self.any_after = False
        self.recovery_s = self.claims.recovery_s
        self.judge_from = self.transient_s  # t from which errors count; moved on by holds
        self.holds, self._was_stopped = 0, False
        self.excused_s = 0.0
        self.inside_last = np.zeros(nf, dtype=bool)
        self.inside_since: list[float | None] = [None] * nf
        self.dmin, self.dmin_t, self.dmin_pair = math.inf, math.nan, 0
        self.max_u = self.max_v = self.max_w = -math.inf
        # frame-paced ticks stand for unequal times: counted in periods, as fractions
        self.paced = getattr(info.fleet, "pacing", "fixed") == "frames"
        count = float if self.paced else np.int64
        self.sat_ticks = np.zeros(n, dtype=count)
        self.sat_run = np.zeros(n, dtype=count)
        self.sat_longest = np.zeros(n, dtype=count)
        self.late, self.compute = Quantiles(), Quantiles()
        self.nu_ok = True

    def on_tick(self, rec: TickRecord) -> None:
        # A robot whose row is missing (NaN: a distributed run's agent sent none) is not
        # judged at that tick: its last known figures stand.
        z, err = rec.front, np.hypot(*(rec.front - rec.target).T)
        dist = rec.distances if len(z) > 1 else np.array([math.inf])
        self.ticks += 1
        # the periods this tick stands for: 1, or a frame-paced tick's time since the last
        w = (rec.t - self.t_last) / self.info.period_s if self.paced and self.ticks > 1 else 1
        self.t_last = rec.t
        self.err_last = np.where(np.isnan(err), self.err_last, err)
        stopped = bool(np.any(rec.stopped))
        if stopped and not self._was_stopped:
            self.holds += 1
        self._was_stopped = stopped
        if stopped and self.recovery_s is not None:
            self.judge_from = max(self.judge_from, rec.t + self.recovery_s)
        if rec.t >= self.judge_from:
            self.any_after = True
            np.fmax(self.err_max_after, err, out=self.err_max_after)
        elif rec.t >= self.transient_s:
            self.excused_s += self.info.period_s * w
        if self.followers and np.isfinite(z).all():
            inside = inside_hull(z[self.followers], z[self.leaders])
            for j, now_inside in enumerate(inside):
                if not now_inside:
                    self.inside_since[j] = None
                elif self.inside_since[j] is None:
                    self.inside_since[j] = float(rec.t)
            self.inside_last = inside
        k = int(np.argmin(np.where(np.isnan(dist), np.inf, dist)))
        if dist[k] < self.dmin:  # strict: the first tick of the closest approach, as argmin
            self.dmin, self.dmin_t, self.dmin_pair = float(dist[k]), float(rec.t), k
        self.max_u = max(self.max_u, float(np.hypot(*rec.u.T).max()))
        self.max_v = max(self.max_v, float(np.abs(rec.v).max()))
        self.max_w = max(self.max_w, float(np.abs(rec.w).max()))
        sat = np.asarray(rec.saturated, dtype=bool)
        self.sat_ticks += sat * w
        self.sat_run = np.where(sat, self.sat_run + w, 0)
        np.maximum(self.sat_longest, self.sat_run, out=self.sat_longest)
        self.late.add(rec.lateness_s * 1e3)
        self.compute.add(rec.compute_s * 1e3)
        if self.U is not None and self.nu_ok:
            self.nu_ok = not np.any(np.hypot(*rec.nominal.T) > self.U + 1e-9)

    def verdict(self) -> Verdict:
        if not self.ticks:
            raise ValueError("no tick was run")
        err_last = self.err_last
        after = self.err_max_after if self.any_after else err_last  # a short run: judged at its end
        pr = self.pairs[self.dmin_pair] if len(self.pairs) else (0, 0)
        dt = self.info.period_s
        ids, fl = self.ids, self.followers
        v = Verdict(
            duration_s=float(self.t_last),
            ticks=self.ticks,
            tracking_final=float(err_last[self.main]) if self.main is not None else math.nan,
            tracking_max_after=float(after[self.main]) if self.main is not None else math.nan,
            formation_final={ids[i]: float(err_last[i]) for i in self.secondary},
            formation_max_after={ids[i]: float(after[i]) for i in self.secondary},
            containment_final=float(err_last[fl].max()) if fl else 0.0,
            containment_max_after=float(after[fl].max()) if fl else 0.0,
            followers_inside_at_end={ids[f]: bool(self.inside_last[j]) for j, f in enumerate(fl)},
            followers_inside_since={ids[f]: self.inside_since[j] for j, f in enumerate(fl)},
            min_distance=float(self.dmin),
            min_distance_t=float(self.dmin_t),
            min_distance_pair=(ids[pr[0]], ids[pr[1]]),
            max_u=self.max_u,
            max_v=self.max_v,
            max_w=self.max_w,
            saturated_s={rid: float(self.sat_ticks[i] * dt) for i, rid in enumerate(ids)},
            saturated_longest_s={rid: float(self.sat_longest[i]) * dt for i, rid in enumerate(ids)},
            lateness_p50_ms=float(self.late.percentile(50)),
            lateness_p99_ms=float(self.late.percentile(99)),
            lateness_max_ms=float(self.late.max),
            compute_p50_ms=float(self.compute.percentile(50)),
            compute_p99_ms=float(self.compute.percentile(99)),
            events=list(self._events),
            holds=self.holds,
            recovery_excused_s=self.excused_s,
            final_in_recovery=self.any_after and self.t_last < self.judge_from,
        )
        v.claims = self._claims(v, self.nu_ok)
        return v

    def _claims(self, v: Verdict, nu_ok: bool) -> list[Claim]:
        excused = (f" (outside {self.excused_s:.1f} s of recovery after {self.holds} hold"
                   f"{'s' if self.holds != 1 else ''}, claims.recovery_s = {self.recovery_s:g} s)"
                   if self.excused_s > 0 else "")
        ctx = ClaimContext(v, self.transient_s, self.claims, excused, v.final_in_recovery)
        out = list(self.law.claims(ctx))
        out.append(Claim(
            "safety",
            v.min_distance >= self.d,
            f"minimum front-point distance {v.min_distance:.4f} m ({'≥' if v.min_distance >= self.d else '<'}"
            f" d = {self.d:g} m) at t = {v.min_distance_t:.2f} s, {v.min_distance_pair[0]}–{v.min_distance_pair[1]}",
        ))
        if self.U is not None and np.isfinite(self.U).any():  # a law without bounds claims none
            out.append(Claim("bounded controls", nu_ok, "‖ν_i‖ ≤ U_i at every tick" + ("" if nu_ok else ": violated")))
        return out
