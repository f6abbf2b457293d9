"""fleetctl: run a decentralized containment law on a fleet of differential-drive robots.

The public surface: what adapters may use (the two interfaces, their base classes and a
link's description of itself, the data types, the clocks, the errors, the exact unicycle
step a simulator needs and the decoder of a recorded channel), each from a layer no higher
than ``sinks`` (tests/test_layers.py), so an adapter reaches nothing above. The
scripting API is :mod:`fleetctl.session` (run, run_fleet) and :mod:`fleetctl.config`
(load_fleet).

Names load on first use, so ``import fleetctl`` (and the command line's first line) costs
nothing.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "fleetctl.interfaces": ("ESTOP", "INITIAL_POSES_KEY", "AdapterContext", "LinkDescription", "MotionModel",
                            "PoseSource", "PoseSourceBase", "RobotLink", "RobotLinkBase"),
    "fleetctl.types": ("EMPTY_FRAME", "BodyArrays", "BodyPose", "PoseFrame", "RobotStatus"),
    "fleetctl.clock": ("Clock", "MonotonicClock", "SimClock"),
    "fleetctl.control.kinematics": ("integrate_arc",),
    "fleetctl.sinks.reading": ("read_recording",),
    "fleetctl.errors": ("AdapterError", "AdapterNotFound", "ClosedError", "ConfigError", "FleetError", "LinkError",
                        "LinkTimeout", "PoseSourceError"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted([*_WHERE, "__version__"])


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        value = getattr(importlib.import_module(_WHERE[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'fleetctl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
