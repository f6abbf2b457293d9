"""The two adapter interfaces and the base classes that hold their shared behaviour.

    PoseSource  (NatNet, simulated, replay):  start() / latest() / close()
                                              and, to pace the loop by frames, wait_frame() / wake()
    RobotLink   (ARIA, simulated):            connect() / send(v, w) / stop() / status() / close()
                                              and describe(): what the link does to a command

An adapter class is constructed as ``cls(settings, context)`` for a pose source and
``cls(robot, settings, context)`` for a robot link, where ``settings`` is the adapter's
own settings model (``cls.Settings``) and ``context`` an :class:`AdapterContext`.
Adapters are found by name in :mod:`fleetctl.registry`. The base layer: adapters reach
it through ``fleetctl``'s public names, and it imports nothing above it.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import structlog

from fleetctl.clock import Clock
from fleetctl.errors import ClosedError
from fleetctl.types import PoseFrame, RobotStatus

log = structlog.get_logger(__name__)

#: ``AdapterContext.shared`` key: {robot id: (x, y, theta)} start poses for a simulated run
#: (a preflight starts its simulation from the poses measured in the lab).
INITIAL_POSES_KEY = "sim.initial_poses"

#: Capability of a link whose robot has an emergency stop (``estop()``, ARIA's E_STOP).
ESTOP = "estop"


class MotionModel(Protocol):
    """How a robot's drive follows the setpoint its link carries (its firmware's ramps)."""

    def follow(self, drive: tuple[float, float], setpoint: tuple[float, float], dt: float) -> tuple[float, float]:
        """(v m/s, w rad/s) the robot drives ``dt`` s after driving ``drive``, told ``setpoint``."""


@dataclass(frozen=True)
class LinkDescription:
    """What a robot link does to a command, as the link says it (``RobotLink.describe()``).

    None means nothing to say: a link that carries every command at once, exactly, to a
    robot that drives it at once (the simulated one). The preflight and ``replay
    --compare-sim`` drive their simulated robots as ``command_rate_hz``, ``resolution`` and
    ``motion`` say; the start-up lines print the rates.

    capacity_hz: full setpoints per second the link can carry (ARIA: its byte budget).
    command_rate_hz: setpoints per second it writes; the newest command waits for the next write.
    command_timeout_s: s without a send after which the link stops its robot.
    resolution: (m/s, rad/s) steps a command is carried in (ARIA: 1 mm/s, 1 deg/s).
    motion: how the robot follows a setpoint (an AmigoBot's acceleration ramps).
    """

    capacity_hz: float | None = None
    command_rate_hz: float | None = None
    command_timeout_s: float | None = None
    resolution: tuple[float, float] | None = None
    motion: MotionModel | None = None

    @property
    def changes_commands(self) -> bool:
        """Whether the robot drives anything but each command, at once, as sent."""
        return any(x is not None for x in (self.command_rate_hz, self.resolution, self.motion))


@runtime_checkable
class PoseSource(Protocol):
    def start(self) -> None: ...
    def latest(self) -> PoseFrame: ...
    def status(self) -> Mapping[str, Any]: ...
    def close(self) -> None: ...


class FramePaced(Protocol):
    """A pose source that can pace the loop by its frames (``pacing: frames``): the loop
    waits in ``wait_frame`` instead of polling ``latest()``.

    ``wait_frame(deadline_ns)`` blocks until a frame newer than the one ``latest()`` last
    returned has arrived (True), or until ``deadline_ns`` on the loop's clock (False); a
    frame that arrived before the call counts at once. ``wake()`` ends a pending wait early
    (an operator stop), and every later one. Frames that arrive between two ``latest()``
    calls are coalesced: ``latest()`` gives the newest.
    """

    def wait_frame(self, deadline_ns: int) -> bool: ...
    def wake(self) -> None: ...


def frame_paced(source: PoseSource) -> FramePaced | None:
    """The source as a :class:`FramePaced` one, or None if it cannot pace the loop."""
    ok = callable(getattr(source, "wait_frame", None)) and callable(getattr(source, "wake", None))
    return source if ok else None  # type: ignore[return-value]


@runtime_checkable
class RobotLink(Protocol):
    """A robot's link. ``send`` carries (v, w) as given, within the robot's limits (the loop
    applies them); a command the link cannot carry is refused with a LinkError, never
    changed. ``capabilities`` declares the optional calls it supports (:data:`ESTOP`).
    ``describe()`` says what the link does to a command; it holds before ``connect()``
    (which alone reaches the robot), and may sharpen after it."""

    robot_id: str
    capabilities: frozenset[str]

    def connect(self) -> None: ...
    def send(self, v: float, w: float) -> None: ...
    def stop(self) -> None: ...
    def estop(self) -> None: ...
    def status(self) -> RobotStatus: ...
    def describe(self) -> LinkDescription: ...
    def close(self) -> None: ...


@dataclass
class AdapterContext:
    """What the runtime hands every adapter it opens.

    fleet: the validated fleet config (``fleetctl.config.Fleet``).
    clock: the loop's clock; adapters stamp times with it.
    shared: a per-run dictionary that adapters of one family use to share state
        (the simulated pose source and the simulated robots share one world).
    """

    fleet: Any
    clock: Clock
    shared: dict[str, Any] = field(default_factory=dict)


class _Closable:
    """Idempotent close, context manager and use-after-close errors."""

    def __init__(self) -> None:
        self._closed = False
        self._close_lock = threading.Lock()

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise ClosedError(f"{type(self).__name__} is closed")

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._close()

    def _close(self) -> None:
        """Release resources; called once."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class PoseSourceBase(_Closable):
    """Optional base class for pose sources: implement ``_start`` and ``_latest``."""

    def start(self) -> None:
        self._check_open()
        self._start()

    def latest(self) -> PoseFrame:
        self._check_open()
        return self._latest()

    def status(self) -> Mapping[str, Any]:
        """Counters and state for the recording (drops, errors, staleness)."""
        return {}

    def _start(self) -> None:
        pass

    def _latest(self) -> PoseFrame:
        raise NotImplementedError

    def __enter__(self):
        self.start()
        return self


class RobotLinkBase(_Closable):
    """Optional base class for robot links: implement the ``_`` hooks.

    ``close()`` always tries to stop the robot first, whatever happened before. A link
    with an emergency stop adds :data:`ESTOP` to ``capabilities`` and overrides ``estop``.
    """

    capabilities: frozenset[str] = frozenset()

    def __init__(self, robot_id: str) -> None:
        super().__init__()
        self.robot_id = robot_id

    def connect(self) -> None:
        self._check_open()
        self._connect()

    def send(self, v: float, w: float) -> None:
        self._check_open()
        self._send(float(v), float(w))

    def stop(self) -> None:
        self._check_open()
        self._stop()

    def estop(self) -> None:
        raise NotImplementedError(f"{type(self).__name__} has no emergency stop")

    def status(self) -> RobotStatus:
        return self._status()

    def describe(self) -> LinkDescription:
        """Nothing special: each command carried at once, as sent (override to say more)."""
        return LinkDescription()

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._stop()
        except Exception as exc:  # closing must go on: release the port whatever happened
            log.warning("stop on close failed", robot=self.robot_id, error=str(exc))
        finally:
            self._close()

    def _connect(self) -> None:
        pass

    def _send(self, v: float, w: float) -> None:
        raise NotImplementedError

    def _stop(self) -> None:
        self._send(0.0, 0.0)

    def _status(self) -> RobotStatus:
        return RobotStatus(connected=not self._closed)

    def __enter__(self):
        self.connect()
        return self
