"""The observer interface: a sink (recorder, verdict, telemetry, progress, live view)
subclasses :class:`Sink` and overrides what it observes; the loop calls ``on_start``, then
``on_tick`` and ``on_event`` as they come, then ``on_stop``.
"""

from __future__ import annotations

from pathlib import Path

from fleetctl.reasons import Ending
from fleetctl.records import Event, RunInfo, TickRecord


class Sink:
    """Observes a run. Every method is a no-op: override what you need."""

    #: The file a sink writes, if it writes one (a recorder).
    path: Path | None = None
    #: Whether ``on_tick`` reads ``TickRecord.distances`` (every pair, O(N²)): a sink that
    #: does not says so, and the loop skips them when no sink does.
    needs_distances: bool = True

    def on_start(self, info: RunInfo) -> None:
        """Before the first tick (a sink that cannot start fails before a robot connects)."""

    def on_tick(self, record: TickRecord) -> None:
        """After every tick, on the loop's thread: keep it short."""

    def on_event(self, event: Event) -> None:
        """On every safety and lifecycle event."""

    def on_stop(self, ending: Ending) -> None:
        """After every robot was stopped and its link closed."""
