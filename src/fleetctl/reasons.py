"""Why a robot is held or stopped, and why a run ended: typed, with their exit statuses.

    Hold      a robot is commanded to stop (or every robot is held), and why
    End       why a run ended; each kind has the command line's exit status
    Ending    an End with its detail ("SIGINT", "link_lost (R2) with policy stop_all")

The values are the strings recorded in events, so recordings stay readable as text.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

#: The command line's exit statuses (README, "Command line").
EXIT_OK, EXIT_ERROR, EXIT_CONFIG, EXIT_CLAIM, EXIT_REFUSED, EXIT_SAFETY, EXIT_INTERRUPTED = 0, 1, 2, 3, 4, 5, 130


class Hold(StrEnum):
    """Why a robot is stopped, or every robot held (a fleet hold)."""

    STALE_POSE = "stale_pose"
    STALE_NEIGHBOUR = "stale_neighbour"
    LINK_LOST = "link_lost"
    ESTOP = "estop"
    GEOFENCE = "geofence"
    BATTERY = "battery"
    STALL = "stall"
    MOTORS_OFF = "motors_off"
    OVERRUN = "overrun"
    NO_POSES = "no_poses"

    @property
    def why(self) -> str:
        """One line for the operator."""
        return _WHY[self]

    @property
    def level(self) -> str:
        return "error" if self in (Hold.ESTOP, Hold.LINK_LOST, Hold.BATTERY) else "warning"


_WHY = {
    Hold.STALE_POSE: "pose stale or not tracked",
    Hold.STALE_NEIGHBOUR: "a neighbour's broadcast is stale",
    Hold.LINK_LOST: "robot link lost",
    Hold.ESTOP: "front-point distance below the hard limit",
    Hold.GEOFENCE: "would leave the geofence",
    Hold.BATTERY: "battery below the stop threshold",
    Hold.STALL: "wheel stalled",
    Hold.MOTORS_OFF: "motors switched off on the robot",
    Hold.OVERRUN: "the loop overran its deadlines",
    Hold.NO_POSES: "the pose source delivers no fresh pose",
}


class End(StrEnum):
    """Why a run ended."""

    DURATION = "duration"  # ran its course: the verdict decides the exit status
    OPERATOR = "operator"  # Ctrl-C, SIGTERM, a Zenoh or console stop
    SAFETY = "safety"  # a stop_all policy, an ``all`` e-stop
    ERROR = "error"  # an exception in the loop or an adapter

    @property
    def exit_status(self) -> int | None:
        """The exit status this ending imposes (None: the verdict's)."""
        return {End.DURATION: None, End.OPERATOR: EXIT_INTERRUPTED, End.SAFETY: EXIT_SAFETY, End.ERROR: EXIT_ERROR}[self]


class EventKind(StrEnum):
    """Events other than a robot's stop (whose kind is its :class:`Hold`)."""

    START = "start"
    STOP = "stop"
    PREFLIGHT = "preflight"
    PREFLIGHT_FORCED = "preflight_forced"
    RESUME = "resume"
    HOLD_ALL = "hold_all"
    RELEASE = "release"
    OPERATOR_RESUME = "operator_resume"
    BATTERY_LOW = "battery_low"
    STOP_ALL = "stop_all"
    LINK_ERRORS = "link_errors"
    COMMAND_IGNORED = "command_ignored"


@dataclass(frozen=True, slots=True)
class Ending:
    """Why a run ended, and the detail an operator reads."""

    end: End
    detail: str = ""

    def __str__(self) -> str:
        return f"{self.end.value}: {self.detail}" if self.detail else self.end.value

    @property
    def by_operator(self) -> bool:
        return self.end is End.OPERATOR


def event_kind(text: str) -> EventKind | Hold:
    """The kind of a recorded event, from its text."""
    try:
        return EventKind(text)
    except ValueError:
        return Hold(text)


def cause_of(text: str | None) -> Hold | End | None:
    """The cause of a recorded event, from its text (None for an older recording)."""
    if text is None:
        return None
    try:
        return Hold(text)
    except ValueError:
        return End(text)
