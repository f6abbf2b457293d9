"""Open a fleet's adapters by name: its pose source and one robot link per robot; ask its
robot links what they do to a command."""

from __future__ import annotations

from fleetctl.clock import Clock, SimClock
from fleetctl.config import Adapter, Fleet
from fleetctl.interfaces import AdapterContext, LinkDescription, PoseSource, RobotLink
from fleetctl.registry import (
    POSE_SOURCE_GROUP,
    ROBOT_LINK_GROUP,
    load_adapter,
    validate_settings,
)


def open_adapters(
    fleet: Fleet, clock: Clock, dry_run: bool, shared: dict | None = None, poses: Adapter | None = None
) -> tuple[PoseSource, dict[str, RobotLink], AdapterContext, tuple[str, str]]:
    """Construct the pose source and one link per robot (sim ones for a dry run).

    ``poses`` replaces the pose source (e.g. ``Adapter(kind="replay", settings={"path": ...})``).
    """
    context = AdapterContext(fleet=fleet, clock=clock, shared={} if shared is None else shared)
    src_cfg = fleet.pose_source if not dry_run else fleet.pose_source.model_copy(update={"kind": "sim", "settings": {}})
    src_cfg = poses or src_cfg
    # a dry run keeps the settings of a fleet that names the sim link itself
    keep_link = not dry_run or fleet.robot_link.kind == "sim"
    link_cfg = fleet.robot_link if keep_link else fleet.robot_link.model_copy(update={"kind": "sim", "settings": {}})
    src_cls = load_adapter(POSE_SOURCE_GROUP, src_cfg.kind)
    link_cls = load_adapter(ROBOT_LINK_GROUP, link_cfg.kind)
    source = src_cls(validate_settings(src_cls, src_cfg.settings), context)
    link_settings = validate_settings(link_cls, link_cfg.settings)
    links = {r.id: link_cls(r, link_settings, context) for r in fleet.robots}
    return source, links, context, (src_cfg.kind, link_cfg.kind)


def describe_links(fleet: Fleet) -> dict[str, LinkDescription]:
    """What the fleet's own robot links say they do to a command, one per robot.

    Asked of links made for it and never connected (a link reaches its robot only in
    ``connect()``), so a simulation can drive its robots as the lab's links will."""
    cls = load_adapter(ROBOT_LINK_GROUP, fleet.robot_link.kind)
    settings = validate_settings(cls, fleet.robot_link.settings)
    context = AdapterContext(fleet=fleet, clock=SimClock())
    return {r.id: cls(r, settings, context).describe() for r in fleet.robots}
