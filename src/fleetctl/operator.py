"""An operator's commands as the session takes them: who asked, a stop's reason, and the
port they go through (its implementation is the session's ``CommandPort``).

Base-layer types, so an observer that hears commands (the console, Zenoh telemetry) can
hand them over without knowing the loop, its gate or the session's module.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

from fleetctl.reasons import End, Ending


class By(StrEnum):
    """Who gave an operator command."""

    CONSOLE = "console"  # a key on the run's terminal
    ZENOH = "zenoh"  # a put on <prefix>/cmd/**
    SIGNAL = "signal"  # SIGINT, SIGTERM


@dataclass(frozen=True, slots=True)
class OperatorStop:
    """An operator's stop: who asked and why (``key 'q'``, ``cmd/stop: <payload>``, ``SIGINT``)."""

    by: By
    why: str

    @property
    def ending(self) -> Ending:
        """The run's ending: ``console key 'q'``, ``zenoh cmd/stop: …``; a signal's name says itself."""
        return Ending(End.OPERATOR, self.why if self.by is By.SIGNAL else f"{self.by.value} {self.why}")


class OperatorPort(Protocol):
    """The one way an operator's command reaches a session. Every method may be called from
    any thread (and ``stop`` from a signal handler); none blocks on the session."""

    def stop(self, request: OperatorStop) -> None:
        """Stop every robot and end the run."""

    def resume(self, robot_id: str, by: By) -> None:
        """Let a robot whose link came back move again (``link_resume: operator``)."""

    def ignore(self, by: By, detail: str, robot: str | None = None) -> None:
        """A command that was heard but not understood: the session reports it."""
