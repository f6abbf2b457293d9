"""The session's operator-command port: the console, Zenoh's command plane and signal
handlers give their stops and resumes here, never to the loop or its gate.

A stop is handed to the session's own stop at once (it wakes a sleeping loop). Resumes and
commands not understood wait in a queue until the session applies them
(:meth:`CommandPort.apply`): the central loop at the start of its next tick, so what they
cause is stamped with that tick's time. What the session cannot take (an unknown robot, a
robot that is not waiting for the operator) is answered with a ``command_ignored`` event.

Nothing here takes a lock: a deque's append and popleft are atomic, so ``stop`` and
``resume`` are safe from any thread and from a signal handler.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import structlog

from fleetctl.operator import By, OperatorStop
from fleetctl.reasons import Ending, EventKind, Hold
from fleetctl.records import Event

log = structlog.get_logger(__name__)

#: Commands waiting for the session beyond this many are counted, not queued (a flood).
MAX_PENDING = 100
#: At most one log line per this many seconds about ignored or dropped commands (each
#: ignored one is still an event).
IGNORED_LOG_INTERVAL_S = 1.0


class Gate(Protocol):
    """What applying a resume needs of a safety gate."""

    def reasons(self, robot_id: str) -> set[Hold]: ...

    def confirm_resume(self, robot_id: str) -> None: ...


@dataclass(frozen=True, slots=True)
class _Pending:
    by: By
    robot: str | None
    ignored: str = ""  # why it cannot be taken; empty: a resume of ``robot``


class CommandPort:
    """The operator's commands for robots ``ids``, of which this session drives ``drives``
    (default: all; an agent drives one and leaves the others' resumes to their agents).

    on_stop: the session's own stop (any thread, a signal handler). The session applies the
    rest at the start of its next tick (:meth:`apply`).
    """

    def __init__(self, ids: Sequence[str], on_stop: Callable[[Ending], None], *,
                 drives: Sequence[str] | None = None):
        self.ids = tuple(ids)
        self.drives = frozenset(self.ids if drives is None else drives)
        self._on_stop = on_stop
        self._pending: deque[_Pending] = deque()
        self.dropped = 0  # commands beyond MAX_PENDING
        self.ignored = 0
        self._logged_at = -1e9

    # ------------------------------------------------------------------ any thread

    def stop(self, request: OperatorStop) -> None:
        self._on_stop(request.ending)  # nothing logged: a signal handler must not wait on a logger

    def resume(self, robot_id: str, by: By) -> None:
        if robot_id not in self.ids:
            self._queue(_Pending(by, None, f"resume of unknown robot {robot_id[:64]!r}"))
        elif robot_id in self.drives:
            self._queue(_Pending(by, robot_id))
        # else: another agent's robot, which that agent answers

    def ignore(self, by: By, detail: str, robot: str | None = None) -> None:
        if robot in self.ids and robot not in self.drives:
            return  # about another agent's robot: that agent reports it
        # an unknown name stays in the detail, out of the event's robots
        self._queue(_Pending(by, robot if robot in self.ids else None, detail))

    @property
    def pending(self) -> bool:
        return bool(self._pending)

    # ------------------------------------------------------------------ the session

    def apply(self, t: float, gate: Gate) -> list[Event]:
        """Apply the queued commands, oldest first, at the session's time ``t``: a robot
        held for its lost link is confirmed to ``gate`` (whose next check records it); every
        other command is answered by the returned ``command_ignored`` events."""
        events, confirmed = [], set()
        while self._pending:
            cmd = self._pending.popleft()
            if cmd.ignored:
                events.append(self._ignored(t, cmd, cmd.ignored))
            elif Hold.LINK_LOST not in gate.reasons(cmd.robot):
                events.append(self._ignored(t, cmd, f"resume of {cmd.robot}: it is not waiting for the operator"))
            elif cmd.robot not in confirmed:  # a repeated key or put confirms once
                confirmed.add(cmd.robot)
                gate.confirm_resume(cmd.robot)
                log.warning("operator confirmed resume", robot=cmd.robot, by=cmd.by.value)
        return events

    def _queue(self, cmd: _Pending) -> None:
        if len(self._pending) >= MAX_PENDING:
            self.dropped += 1
            self._say("operator commands dropped: too many at once", by=cmd.by.value, dropped_so_far=self.dropped)
            return
        self._pending.append(cmd)

    def _ignored(self, t: float, cmd: _Pending, detail: str) -> Event:
        self.ignored += 1
        self._say("operator command ignored", detail=detail, by=cmd.by.value, ignored_so_far=self.ignored)
        robots = (cmd.robot,) if cmd.robot else ()
        return Event(t, EventKind.COMMAND_IGNORED, detail, robots, "warning", data={"by": cmd.by.value})

    def _say(self, message: str, **fields) -> None:
        """A warning, at most one per IGNORED_LOG_INTERVAL_S (a flood is counted, not printed)."""
        now = time.monotonic()
        if now - self._logged_at >= IGNORED_LOG_INTERVAL_S:
            self._logged_at = now
            log.warning(message, **fields)
