"""Adapters and laws by name: the entry-point groups a pose source, a robot link or a
control law registers in.

Like python-can's interface table: an adapter is imported only when a fleet names it, an
unknown name lists the known ones, and a failed import names the adapter and its cause.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any

from fleetctl.errors import AdapterError, AdapterNotFound

POSE_SOURCE_GROUP = "fleetctl.pose_sources"
ROBOT_LINK_GROUP = "fleetctl.robot_links"
LAW_GROUP = "fleetctl.laws"


def available(group: str) -> list[str]:
    """Names of the adapters registered in ``group``."""
    return sorted(ep.name for ep in entry_points(group=group))


def load_adapter(group: str, name: str, what: str = "adapter") -> type:
    """The class registered as ``name`` in ``group`` (an adapter, or a law); imported only now."""
    matches = [ep for ep in entry_points(group=group) if ep.name == name]
    if not matches:
        known = ", ".join(available(group)) or "none"
        raise AdapterNotFound(f"no {what} {name!r} in {group} (known: {known})")
    ep = matches[0]
    try:
        return ep.load()
    except Exception as exc:  # an import error must name what failed to import
        raise AdapterError(f"{what} {name!r} ({ep.value}) failed to import: {exc}") from exc


def validate_settings(adapter_cls: type, settings: Any) -> Any:
    """An adapter's settings as its own ``Settings`` model (or as given if it has none)."""
    model = getattr(adapter_cls, "Settings", None)
    if model is None or isinstance(settings, model):
        return settings
    return model.model_validate(settings or {})


def load_law(name: str) -> type:
    """The law class registered as ``name`` in ``fleetctl.laws``; imported only now."""
    return load_adapter(LAW_GROUP, name, "law")


def law_settings(law_cls: type, settings: Any) -> Any:
    """A law's settings as its own ``Settings`` model; a law without one takes none."""
    model = getattr(law_cls, "Settings", None)
    if model is None:
        if settings:
            raise AdapterError(f"law {getattr(law_cls, 'name', law_cls.__name__)!r} takes no law.settings")
        return None
    return settings if isinstance(settings, model) else model.model_validate(settings or {})
