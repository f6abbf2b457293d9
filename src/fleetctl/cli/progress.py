"""What the operator reads while a run goes: the progress line, and the table of safety
events at the end.

:class:`Progress` prints, once a second (rewritten in place on a terminal), the time, the
robots moving and who the gate holds and why (``TickRecord.holds``); :func:`event_table` is
the table printed at the end of a run.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import click

from fleetctl.reasons import Ending, EventKind, Hold
from fleetctl.records import Event, RunInfo, TickRecord
from fleetctl.sinks.base import Sink

#: Events that are not about safety: the table at the end leaves them out.
LIFECYCLE = {EventKind.START, EventKind.STOP, EventKind.PREFLIGHT}
#: Safety events kept for the table; beyond it they are only counted (a flapping pose
#: must not grow memory without bound).
TABLE_ROWS = 200


@dataclass
class EventTable(Sink):
    """The run's safety events, for the table at the end (bounded: :data:`TABLE_ROWS`)."""

    rows: list[Event] = field(default_factory=list)
    left_out: int = 0

    def on_event(self, event: Event) -> None:
        if event.kind in LIFECYCLE:
            return
        if len(self.rows) < TABLE_ROWS:
            self.rows.append(event)
        else:
            self.left_out += 1

    def format(self) -> str:
        return event_table(self.rows, self.left_out)


def event_table(events: list[Event] | list[dict], left_out: int = 0) -> str:
    """A fixed-width table of safety events (Event objects or their dicts), or a line
    saying there was none."""
    rows = [e if isinstance(e, dict) else e.to_dict() for e in events]
    rows = [r for r in rows if r["kind"] not in {k.value for k in LIFECYCLE}]
    if not rows:
        return "safety events: none"
    lines = [f"safety events ({len(rows) + left_out}):", f"  {'t [s]':>8}  {'event':<16} {'robots':<14} reason"]
    for r in rows:
        robots = ",".join(r["robots"]) if len(r["robots"]) < 4 else "all"
        lines.append(f"  {r['t']:8.2f}  {r['kind']:<16} {robots:<14} {r['reason']}")
    if left_out:
        lines.append(f"  ... and {left_out} more (the recording has them all)")
    return "\n".join(lines)


class Progress(Sink):
    """At most one line a second on stderr (rewritten in place on a terminal): elapsed
    and remaining time, robots held and why, and the console's keys if there is one."""

    def __init__(self, duration: float | None, keys: Callable[[], str] | None = None, tty: bool | None = None,
                 echo: Callable[[str, bool], None] | None = None, interval_s: float = 1.0):
        self.duration = duration
        self.keys = keys
        self.tty = sys.stderr.isatty() if tty is None else tty
        self.interval_s = interval_s
        self._echo = echo or (lambda text, nl: click.echo(text, err=True, nl=nl))
        self._next = time.monotonic() + interval_s
        self._width = 0
        self.last_line = ""
        self.n = 0

    def on_start(self, info: RunInfo) -> None:
        self.n = len(info.ids)

    def line(self, rec: TickRecord) -> str:
        """The progress line for ``rec``."""
        if self.duration:
            text = f"t = {rec.t:6.1f}/{self.duration:g} s ({max(self.duration - rec.t, 0.0):.0f} s left)"
        else:
            text = f"t = {rec.t:6.1f} s"
        stopped = int(rec.stopped.sum())
        text += f"  moving {self.n - stopped}/{self.n}"
        why = rec.holds.summary()
        if why:
            text += f"  {why}"
        elif stopped:
            text += f"  {stopped} stopped"
        keys = self.keys() if self.keys else ""
        if keys:
            text += f"  [{keys}]"
        return text

    def on_tick(self, rec: TickRecord) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self.interval_s
        text = self.line(rec)
        self.last_line = text
        if self.tty:
            pad = max(self._width - len(text), 0)
            self._width = len(text)
            self._echo("\r" + text + " " * pad, False)
        else:
            self._echo(text, True)

    def on_event(self, event: Event) -> None:
        # a hold shows at once on the next tick, not up to a second later
        if isinstance(event.kind, Hold) or event.kind in (EventKind.HOLD_ALL, EventKind.RELEASE, EventKind.RESUME):
            self._next = 0.0

    def on_stop(self, ending: Ending) -> None:
        if self.tty and self._width:
            self._echo("", True)
