"""Every event in the log at its own level, so an operator without ``--verbose`` still
sees what stopped a robot."""

from __future__ import annotations

import sys

import structlog

from fleetctl.reasons import Hold
from fleetctl.records import Event
from fleetctl.sinks.base import Sink

log = structlog.get_logger("fleetctl.events")


class EventLog(Sink):
    """Logs every event at its own level: holds and stops as warnings (or errors), the
    rest as info."""

    def __init__(self):
        self.tty = sys.stderr.isatty()

    def on_event(self, event: Event) -> None:
        level = event.level if event.level in ("warning", "error") else "info"
        if self.tty and level != "info":  # clear the progress line this one replaces
            sys.stderr.write("\r\x1b[K")
        if isinstance(event.kind, Hold) and level == "info":
            level = "warning"
        getattr(log, level)(event.kind.value, reason=event.reason, robots=list(event.robots), t=round(event.t, 3))
