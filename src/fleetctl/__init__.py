"""fleetctl: run a decentralized containment law on a fleet of differential-drive robots.

The public surface: what adapters may use (the two interfaces, their base classes, the
data types, the clocks, the errors and the exact unicycle step a simulator needs). The
scripting API is ``fleetctl.runtime`` (run, run_fleet) and ``fleetctl.config`` (load_fleet).
"""

from fleetctl._adapters import (
    INITIAL_POSES_KEY,
    AdapterContext,
    PoseSource,
    PoseSourceBase,
    RobotLink,
    RobotLinkBase,
)
from fleetctl._types import EMPTY_FRAME, BodyPose, PoseFrame, RobotStatus
from fleetctl.clock import Clock, MonotonicClock, SimClock
from fleetctl.kinematics import integrate_arc
from fleetctl.errors import (
    AdapterError,
    AdapterNotFound,
    ClosedError,
    ConfigError,
    FleetError,
    LinkError,
    LinkTimeout,
    PoseSourceError,
    SafetyStop,
)

__version__ = "0.1.0"

__all__ = [
    "AdapterContext",
    "AdapterError",
    "AdapterNotFound",
    "BodyPose",
    "Clock",
    "ClosedError",
    "ConfigError",
    "EMPTY_FRAME",
    "FleetError",
    "INITIAL_POSES_KEY",
    "LinkError",
    "LinkTimeout",
    "MonotonicClock",
    "PoseFrame",
    "PoseSource",
    "PoseSourceBase",
    "PoseSourceError",
    "RobotLink",
    "RobotLinkBase",
    "RobotStatus",
    "SafetyStop",
    "SimClock",
    "__version__",
    "integrate_arc",
]
