"""What robot i's tick k hears of its neighbours, by the central loop's rule.

Own pose, neighbours' positions and headings: the pose frame of tick k. Of a neighbour in
an earlier stage (main leader, then secondary leaders, then followers) the ν of tick k, of
any other the ν of tick k − 1; every neighbour's turn rate of tick k − 1. Before tick 0
nothing is fed forward and nothing turns. In lock-step the rule names exact ticks; in real
time the newest broadcast stands in for both. A held neighbour's broadcast carries ν = 0
(the tick's one rule, ``session/tick.py``), so that is what its listeners feed forward.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fleetctl.agents.inbox import Inbox
from fleetctl.agents.links import listens_to, stage_of
from fleetctl.control.law import Broadcast, ContainmentLaw


@dataclass
class Heard:
    """How a tick's broadcasts were heard: age (s) and lag (ticks) per neighbour, and the
    neighbours not heard in time."""

    age_s: dict[str, float] = field(default_factory=dict)
    lag_ticks: dict[str, int] = field(default_factory=dict)
    stale: list[str] = field(default_factory=list)


class HearingRule:
    """Robot i's neighbours and the broadcasts each of its ticks hears from them."""

    def __init__(self, law: ContainmentLaw, i: int, period_ns: int, timeout_s: float, lockstep: bool):
        self.ids, self.i, self.n = tuple(law.ids), i, len(law.ids)
        self.period_s, self.timeout_s, self.lockstep = period_ns * 1e-9, timeout_s, lockstep
        self.neighbours = listens_to(law, i)
        stage = stage_of(law, i)
        self._earlier = {self.ids[j] for j in self.neighbours if stage_of(law, j) < stage}
        # what every tick reads, built once: (row, id, of an earlier stage) per neighbour,
        # the rows the frame fills in, and the law's input before anything is heard
        self._who = [(j, self.ids[j], self.ids[j] in self._earlier) for j in self.neighbours]
        self._mine = np.array([i, *self.neighbours], dtype=np.intp)
        self._silent = Broadcast.silent(self.n)

    def needed(self, k: int) -> dict[str, tuple[int, ...]]:
        """Per neighbour, the ticks of the broadcasts tick k hears: an earlier stage's of
        this tick (its ν) and of the previous one (its turn rate); any other's of the previous."""
        return {rid: _ticks_heard(k, earlier) for _, rid, earlier in self._who}

    def ready(self, inbox: Inbox, k: int) -> bool:
        """Lock-step: tick k's frame is in, and every broadcast it hears (or its agent is gone)."""
        if k not in inbox.frames:
            return False
        return all(rid in inbox.gone or all(t in inbox.heard.get(rid, ()) for t in ticks)
                   for rid, ticks in self.needed(k).items())

    def hear(self, inbox: Inbox, k: int, now_ns: int, z: np.ndarray, theta: np.ndarray,
             ok: np.ndarray) -> tuple[Broadcast, Heard]:
        """The law's input: positions and headings of this robot and its neighbours from the
        frame, the neighbours' ν and turn rates from their broadcasts (NaN for the rest of
        the fleet), and how old and how many ticks behind each broadcast is."""
        heard, silent, mine = Heard(), self._silent, self._mine
        out = Broadcast(silent.z.copy(), silent.nu.copy(), silent.theta.copy(), silent.w.copy())
        out.z[mine], out.theta[mine] = z[mine], theta[mine]
        with inbox.cv:
            got = [self._entries(inbox, k, rid, earlier) for _, rid, earlier in self._who]
            gone = inbox.gone
            for (j, rid, _), (nu_entry, w_entry) in zip(self._who, got):
                if nu_entry is not None:
                    out.nu[j] = nu_entry[0].nu
                if w_entry is not None:
                    out.w[j] = w_entry[0].w
                if not ok[j]:
                    heard.stale.append(rid)  # its position is unknown
                entry = nu_entry or w_entry
                if entry is None:
                    if k > 0 or not self.lockstep:
                        heard.stale.append(rid)
                    continue
                msg, rx = entry
                age = heard.age_s[rid] = (k - msg.tick) * self.period_s if self.lockstep else (now_ns - rx) * 1e-9
                heard.lag_ticks[rid] = k - msg.tick
                if age > self.timeout_s or rid in gone:
                    heard.stale.append(rid)
        return out, heard

    def _entries(self, inbox: Inbox, k: int, rid: str, earlier: bool) -> tuple[tuple | None, tuple | None]:
        """The broadcasts whose ν and whose turn rate tick k hears of neighbour rid (of an
        earlier stage or not)."""
        if not self.lockstep:
            newest = inbox.newest(rid)
            return newest, newest
        ticks, mine = _ticks_heard(k, earlier), inbox.heard.get(rid, {})
        return (mine.get(ticks[0]) if ticks else None), mine.get(k - 1)


def _ticks_heard(k: int, earlier: bool) -> tuple[int, ...]:
    """The ticks of a neighbour's broadcasts that tick k hears, the one whose ν it takes
    first: this tick's and the previous one's of an earlier stage, else the previous one's
    (none before tick 0)."""
    before = (k - 1,) if k >= 1 else ()
    return (k, *before) if earlier else before
