"""The progress line of a run on the operator's terminal."""

from __future__ import annotations

import sys
import time

import click

from fleetctl.reasons import Ending
from fleetctl.sinks.base import Sink, TickRecord


class Progress(Sink):
    """At most one line a second on stderr (rewritten in place on a terminal)."""

    def __init__(self, duration: float | None):
        self.duration = duration
        self.tty = sys.stderr.isatty()
        self._next = time.monotonic() + 1.0

    def on_tick(self, rec: TickRecord) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + 1.0
        total = f"/{self.duration:g}" if self.duration else ""
        text = f"t = {rec.t:7.2f}{total} s  tick {rec.tick}"
        click.echo(f"\r{text}" if self.tty else text, err=True, nl=not self.tty)

    def on_stop(self, ending: Ending) -> None:
        if self.tty:
            click.echo("", err=True)
