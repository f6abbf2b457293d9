"""One control tick, for every robot (the central loop) or for one (an agent).

    TickInput ─▶ ContainmentLaw.step ─u─▶ unicycle_command ─(v, w)─▶ SafetyGate.check ─▶ TickOutput

:func:`run_tick` is the tick's whole computation; its callers only gather the inputs (poses,
what each robot heard, link statuses) and act on the outputs (send, publish, record). The
central loop (``session/loop.py``) calls it with ``rows=None``, an agent
(``agents/agent.py``) with its row, ``Rows([i], …)``: the same numbers, so a lock-step
distributed dry run equals the central one bit for bit.

- **What a held robot broadcasts.** A robot the gate stops broadcasts ν = 0, with its
  front point, heading and commanded turn rate (0) as usual: it does not move, so no
  listener may feed forward a velocity it does not have. This rule is :func:`_broadcast`,
  and nowhere else.
- **One robot's gate.** With ``rows``, the gate sees the computed rows only: every other
  robot stands in as healthy and still (a fresh pose, a connected link, a zero command),
  so no rule holds it and no fleet hold (``hold_all``, no poses) comes from it; the
  distance rule still sees the positions the robot senses. An agent builds its
  :class:`Rows` once: the stand-ins are made once, not every tick.
- **No NaN reaches a link.** A computed row whose u is not finite (an agent's neighbour
  whose position it does not know) is commanded zero; the gate holds that robot
  (``stale_neighbour``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from fleetctl.config import Fleet
from fleetctl.control.kinematics import unicycle_command
from fleetctl.control.law import Broadcast, ContainmentLaw, LawOutput
from fleetctl.session.gate import Decision, GateInput, SafetyGate
from fleetctl.session.statuses import LinkStatuses
from fleetctl.types import RobotStatus

@dataclass(frozen=True, slots=True)
class LimitArrays:
    """Per robot, in fleet order: front-point distance l (m), speed (m/s) and turn-rate
    (rad/s) limits (inf: none)."""

    l: np.ndarray
    v_max: np.ndarray
    w_max: np.ndarray

    @classmethod
    def of(cls, fleet: Fleet, ids: Sequence[str]) -> LimitArrays:
        robots = [fleet.robot(rid) for rid in ids]

        def limit(name: str) -> np.ndarray:
            return np.array([math.inf if x is None else x for x in (fleet.limit(r, name) for r in robots)], dtype=float)

        return cls(limit("l"), limit("v_max"), limit("w_max"))

    def rows(self, rows: Sequence[int]) -> LimitArrays:
        return LimitArrays(self.l[rows], self.v_max[rows], self.w_max[rows])


# TickInput and TickOutput are made every tick: plain slots (a frozen dataclass's __init__
# costs several times more).


@dataclass(slots=True)
class TickInput:
    """One tick's inputs.

    Of the whole fleet (n rows, fleet order): ``heard``, the law's input (each robot's
    newest broadcast; the computed rows' front points and headings are this tick's), and
    ``sensed``, the positions sensed for avoidance and the distance rule (NaN: not sensed).
    Of the computed rows only (n entries, or one per row of ``rows``): ``fresh`` (the pose
    is fresh and tracked), ``statuses`` (the links'), ``send_failed`` (the link's last send
    failed), ``heard_fresh`` (an agent: its neighbours' broadcasts are fresh; None: not
    judged). t: s; lateness_s: how late the tick started, s.
    """

    t: float
    heard: Broadcast
    sensed: np.ndarray
    fresh: np.ndarray
    statuses: LinkStatuses | Sequence[RobotStatus]
    send_failed: np.ndarray
    lateness_s: float
    heard_fresh: np.ndarray | None = None


@dataclass(slots=True)
class TickOutput:
    """What a tick computed.

    law: the law's output (reference, target, nominal, repulsive; n rows, meaningful in the
    computed ones). Of the computed rows (n entries, or one per row of ``rows``): v (m/s),
    w (rad/s), the commands (0 for a stopped robot); u, the front-point velocity within
    the limits (n×2, m/s); saturated, a limit scaled u of a moving robot; stopped.
    broadcast: what every computed robot publishes (n rows). decision: the gate's events,
    e-stops, ending and holds.
    """

    law: LawOutput
    v: np.ndarray
    w: np.ndarray
    u: np.ndarray
    saturated: np.ndarray
    stopped: np.ndarray
    broadcast: Broadcast
    decision: Decision


def run_tick(law: ContainmentLaw, gate: SafetyGate, limits: LimitArrays, inp: TickInput,
             rows: Sequence[int] | Rows | None = None) -> TickOutput:
    """The law, the (v, w) mapping and the gate for ``rows`` (None: every robot; an agent
    passes its :class:`Rows`, built once, so that what it hands the gate is reused)."""
    if rows is not None and not isinstance(rows, Rows):
        rows = Rows(rows, len(inp.sensed), limits)
    out, sent = law.step(inp.t, inp.heard, inp.sensed, None if rows is None else rows.rows)
    if rows is None:
        theta, u, lim = inp.heard.theta, out.u, limits
    else:
        theta, u, lim = inp.heard.theta[rows.index], _finite(out.u[rows.index]), rows.limits
    v, w, u, saturated = unicycle_command(u, theta, lim.l, lim.v_max, lim.w_max)
    facts = _gate_input(inp, theta, v, w, out) if rows is None else rows.gate_input(inp, theta, v, w, out)
    decision = gate.check(facts)
    stopped = decision.stopped if rows is None else decision.stopped[rows.index]
    if np.count_nonzero(stopped):
        v, w, saturated = np.where(stopped, 0.0, v), np.where(stopped, 0.0, w), saturated & ~stopped
    return TickOutput(out, v, w, u, saturated, stopped, _broadcast(sent, decision.stopped, w, rows), decision)


def _broadcast(sent: Broadcast, stopped: np.ndarray, w: np.ndarray, rows: Rows | None) -> Broadcast:
    """What the computed robots publish: front point, heading, commanded turn rate, and the
    ν the law fed forward, or 0 for a held robot (the module's rule: it does not move)."""
    if rows is not None:
        w_all = sent.w.copy()
        w_all[rows.index] = w
        w = w_all
    nu = np.where(stopped[:, None], 0.0, sent.nu) if np.count_nonzero(stopped) else sent.nu
    return Broadcast(sent.z, nu, sent.theta, w)


def _gate_input(inp: TickInput, theta: np.ndarray, v: np.ndarray, w: np.ndarray, out: LawOutput) -> GateInput:
    """The whole fleet's gate input. The law's ``apart`` and ``pairs`` were found among the
    same sensed positions."""
    return GateInput(inp.t, inp.sensed, theta, v, w, inp.fresh, inp.statuses, inp.send_failed, inp.lateness_s,
                     inp.heard_fresh, out.apart, getattr(out, "pairs", None))


class Rows:
    """The rows one tick computes, and what the gate sees of the other robots: they stand
    in as healthy and still (fresh, linked, heading 0, commanded zero).

    Built once by an agent and reused every tick: the rows' limits are picked once, and the
    stand-in arrays are read-only and kept while the rows' own values repeat, so that the
    gate's settled link rules see the very arrays of the last tick and return at once
    (``SafetyGate._links_unchanged``), as they do for a central loop's unchanged statuses.
    """

    #: At most this many patterns of the rows' flags are kept (2 per flag for one row).
    KEEP = 64

    def __init__(self, rows: Sequence[int], n: int, limits: LimitArrays):
        self.rows = [int(k) for k in rows]  # as the law is given them
        self.index = np.array(self.rows, dtype=np.intp)
        self.n = n
        self.limits = limits.rows(self.index)
        self._flags: dict[tuple[bool, bytes], np.ndarray] = {}
        self._status_key: tuple | None = None
        self._status: LinkStatuses | None = None

    def gate_input(self, inp: TickInput, theta: np.ndarray, v: np.ndarray, w: np.ndarray,
                   out: LawOutput) -> GateInput:
        theta_all, v_all, w_all = np.zeros(self.n), np.zeros(self.n), np.zeros(self.n)
        theta_all[self.index], v_all[self.index], w_all[self.index] = theta, v, w
        heard_fresh = None if inp.heard_fresh is None else self._flag(True, inp.heard_fresh)
        return GateInput(inp.t, inp.sensed, theta_all, v_all, w_all, self._flag(True, inp.fresh),
                         self.statuses(inp.statuses), self._flag(False, inp.send_failed), inp.lateness_s,
                         heard_fresh, out.apart, getattr(out, "pairs", None))

    def _flag(self, others: bool, mine: np.ndarray) -> np.ndarray:
        """A read-only flag per robot: ``mine`` in the rows, ``others`` elsewhere."""
        mine = np.asarray(mine, dtype=bool)
        key = (others, mine.tobytes())
        got = self._flags.get(key)
        if got is None:
            if len(self._flags) >= self.KEEP:
                self._flags.clear()
            got = np.full(self.n, others)
            got[self.index] = mine
            got.flags.writeable = False
            self._flags[key] = got
        return got

    def statuses(self, statuses: LinkStatuses | Sequence[RobotStatus]) -> LinkStatuses:
        """The rows' link statuses; every other robot's is a healthy link's: connected, not
        lost, motors on, no battery reading, not stalled, no counters."""
        mine = statuses if isinstance(statuses, LinkStatuses) else None
        if mine is None:
            key = tuple((s.lost, s.connected, s.battery_v, s.stalled, s.motors_enabled) for s in statuses)
        else:
            key = tuple(getattr(mine, name).tobytes() for name in LinkStatuses.ARRAYS)
        if key != self._status_key:
            self._status = _stand_in_statuses(self.n, self.index, LinkStatuses.of(statuses) if mine is None else mine)
            self._status_key = key
        counters = mine.counters if mine is not None else [s.counters for s in statuses]
        if mine is None and not any(c is not None for c in counters):
            counters = None
        if counters is None:
            return self._status
        every = [None] * self.n
        for k, c in zip(self.index.tolist(), counters):
            every[k] = c
        return replace(self._status, counters=every)


def _stand_in_statuses(n: int, rows: np.ndarray, mine: LinkStatuses) -> LinkStatuses:
    """Read-only arrays of ``mine`` in ``rows``, a healthy link's elsewhere (no counters)."""
    arrays = {"lost": np.zeros(n, dtype=bool), "connected": np.ones(n, dtype=bool), "battery_v": np.full(n, math.nan),
              "stalled": np.zeros(n, dtype=bool), "motors": np.ones(n, dtype=bool)}
    for name, values in arrays.items():
        values[rows] = getattr(mine, name)
        values.flags.writeable = False
    return LinkStatuses(**arrays)


def _finite(u: np.ndarray) -> np.ndarray:
    """u with every row that is not finite set to zero."""
    ok = np.isfinite(u).all(axis=1)
    return u if ok.all() else np.where(ok[:, None], u, 0.0)
