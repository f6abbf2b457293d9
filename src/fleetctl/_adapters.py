"""The two adapter interfaces, the base classes that hold their shared
behaviour, and the registry that finds adapters by name through entry points.

    PoseSource  (NatNet, simulated, replay):  start() / latest() / close()
    RobotLink   (ARIA, simulated):            connect() / send(v, w) / stop() / status() / close()

An adapter class is constructed as ``cls(settings, context)`` for a pose source and
``cls(robot, settings, context)`` for a robot link, where ``settings`` is the adapter's
own mapping from the fleet file and ``context`` an :class:`AdapterContext`.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Protocol, runtime_checkable

import structlog

from fleetctl._types import PoseFrame, RobotStatus
from fleetctl.clock import Clock
from fleetctl.errors import AdapterError, AdapterNotFound, ClosedError

log = structlog.get_logger(__name__)

#: ``AdapterContext.shared`` key: {robot id: (x, y, theta)} start poses for a simulated run
#: (a preflight starts its simulation from the poses measured in the lab).
INITIAL_POSES_KEY = "sim.initial_poses"

POSE_SOURCE_GROUP = "fleetctl.pose_sources"
ROBOT_LINK_GROUP = "fleetctl.robot_links"


@runtime_checkable
class PoseSource(Protocol):
    def start(self) -> None: ...
    def latest(self) -> PoseFrame: ...
    def close(self) -> None: ...


@runtime_checkable
class RobotLink(Protocol):
    robot_id: str

    def connect(self) -> None: ...
    def send(self, v: float, w: float) -> None: ...
    def stop(self) -> None: ...
    def status(self) -> RobotStatus: ...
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

    ``close()`` always tries to stop the robot first, whatever happened before.
    """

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

    def status(self) -> RobotStatus:
        return self._status()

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


def available(group: str) -> list[str]:
    """Names of the adapters registered in ``group``."""
    return sorted(ep.name for ep in entry_points(group=group))


def load_adapter(group: str, name: str) -> type:
    """The adapter class registered as ``name`` in ``group``; imported only now."""
    matches = [ep for ep in entry_points(group=group) if ep.name == name]
    if not matches:
        known = ", ".join(available(group)) or "none"
        raise AdapterNotFound(f"no adapter {name!r} in {group} (known: {known})")
    ep = matches[0]
    try:
        return ep.load()
    except Exception as exc:  # an adapter's import error must name the adapter
        raise AdapterError(f"adapter {name!r} ({ep.value}) failed to import: {exc}") from exc
