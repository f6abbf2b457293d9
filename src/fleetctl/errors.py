"""fleetctl's exceptions.

    FleetError
    ├── ConfigError            a fleet file is invalid (carries every problem found)
    ├── AdapterError           an adapter cannot be found, loaded or used
    │   ├── AdapterNotFound    no adapter registered under that name
    │   ├── LinkError          a robot link failed (carries robot_id)
    │   │   └── LinkTimeout    ... by not answering in time (also a TimeoutError)
    │   ├── PoseSourceError    a pose source failed
    │   └── ClosedError        an adapter was used after close()
    ├── LawError               a control law failed at run time (carries the law's name)
    ├── RunAborted             a run stopped before its first tick (carries its Ending)
    └── PreflightRefused       the preflight predicts an unsafe run (carries its verdict)

The last two are defined where they are raised (fleetctl.session). Why a run ended is
a :class:`fleetctl.reasons.Ending`, not an exception.
"""

from __future__ import annotations

from dataclasses import dataclass


class FleetError(Exception):
    """Base of every error fleetctl raises on purpose."""


@dataclass(frozen=True)
class ConfigProblem:
    """One problem in a fleet file: where it is and what is wrong."""

    file: str
    line: int | None
    key: str
    message: str

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line else self.file
        return f"{where}: {self.key or '<root>'}: {self.message}"


class ConfigError(FleetError):
    """A fleet file is invalid; ``problems`` lists each problem, one per line."""

    def __init__(self, problems: list[ConfigProblem]):
        self.problems = problems
        super().__init__("\n".join(str(p) for p in problems))


class LawError(FleetError):
    """A control law failed at run time (a NaN, a wrong shape, an exception in its step)."""

    def __init__(self, law: str, message: str):
        super().__init__(f"law {law!r}: {message}")
        self.law = law


class AdapterError(FleetError):
    """An adapter cannot be found, loaded or used."""


class AdapterNotFound(AdapterError, LookupError):
    """No adapter is registered under the requested name."""


class PoseSourceError(AdapterError):
    """A pose source failed."""


class ClosedError(AdapterError):
    """An adapter was used after it was closed."""


class LinkError(AdapterError):
    """A robot link failed."""

    def __init__(self, message: str, robot_id: str | None = None):
        self.robot_id = robot_id
        super().__init__(f"{robot_id}: {message}" if robot_id else message)


class LinkTimeout(LinkError, TimeoutError):
    """A robot did not answer in time."""
