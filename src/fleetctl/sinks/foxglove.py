"""Foxglove's own messages of a run, built with the Foxglove SDK's message types.

The SDK encodes them (protobuf, with the schemas Foxglove ships), so Foxglove opens the
channels without a plugin and no schema is written here. The control frame is planar:
messages put it in the ``world`` frame at z = 0, each heading θ a rotation about +z.
Lengths in m; timestamps are the tick's clock time (the recording's log time).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from fleetctl.control.geometry import hull_outline
from fleetctl.sinks.protobuf import Template, stamps

#: The fixed frame every message is expressed in.
WORLD_FRAME = "world"
#: AmigoBot footprint drawn in the scene: diameter and height of its cylinder, m.
ROBOT_DIAMETER_M = 0.30
ROBOT_HEIGHT_M = 0.10

#: Role colours (r, g, b): main leader red, secondary leaders orange, followers blue.
ROLE_COLORS = {"main_leader": (0.85, 0.15, 0.15), "leader": (0.95, 0.55, 0.10), "follower": (0.15, 0.45, 0.85)}
_STOPPED = (0.5, 0.5, 0.5)
_LOG_LEVELS = {"debug": LogLevel.Debug, "info": LogLevel.Info, "warning": LogLevel.Warning, "warn": LogLevel.Warning,
               "error": LogLevel.Error, "critical": LogLevel.Fatal, "fatal": LogLevel.Fatal}
_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_TARGET_SIZE_M = 0.05  # the diameter of a target's sphere


def timestamp(t_ns: int) -> Timestamp:
    """Foxglove time of a clock time in ns (clamped at 0: Foxglove times are unsigned)."""
    sec, nsec = divmod(max(0, int(t_ns)), 1_000_000_000)
    return Timestamp(sec, nsec)


def color(rgb: Sequence[float], a: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, zw: Sequence[float] | None = None) -> Pose:
    """A pose at (x, y, z), rotated by the quaternion (0, 0, z, w) ``zw`` (None: none)."""
    orientation = _IDENTITY if zw is None else Quaternion(x=0.0, y=0.0, z=zw[0], w=zw[1])
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=orientation)


def line(points: np.ndarray, rgb: Sequence[float], loop: bool = False, thickness: float = 0.02) -> LinePrimitive:
    """A line through planar ``points`` (k×2, m); ``thickness`` in m."""
    kind = LinePrimitiveLineType.LineLoop if loop else LinePrimitiveLineType.LineStrip
    pts = [Point3(x=x, y=y, z=0.0) for x, y in np.asarray(points, dtype=float).tolist()]
    return LinePrimitive(type=kind, pose=pose(), thickness=thickness, points=pts, color=color(rgb))


def entity(t_ns: int, entity_id: str, frame_id: str = WORLD_FRAME, metadata: dict[str, str] | None = None,
           **primitives: Any) -> SceneEntity:
    """A scene entity holding ``primitives`` (lifetime 0: until replaced)."""
    meta = [KeyValuePair(key=k, value=v) for k, v in (metadata or {}).items()]
    return SceneEntity(timestamp=timestamp(t_ns), frame_id=frame_id, id=entity_id, metadata=meta, **primitives)


# ------------------------------------------------------------------ messages


def log(t_ns: int, level: str, message: str, name: str = "fleetctl") -> Log:
    """A log line; ``level`` as in :class:`fleetctl.records.Event`."""
    return Log(timestamp=timestamp(t_ns), level=_LOG_LEVELS.get(level.lower(), LogLevel.Unknown), message=message,
               name=name)


def robots_update(t_ns: int, ids: Sequence[str], roles: Sequence[str], l: Sequence[float],
                  stopped: Sequence[bool]) -> SceneUpdate:
    """Every robot, drawn in its own frame (which the transforms move): a cylinder (its
    footprint), an arrow from the wheel axis to the front point (length l, m) and its name,
    grey when stopped. Frame-locked: sent again only when a robot stops or resumes, and now
    and then so that a seek or a late viewer finds it."""
    entities = []
    for robot_id, role, length, still in zip(ids, roles, l, stopped):
        length, still = float(length), bool(still)
        rgb = _STOPPED if still else ROLE_COLORS.get(role, _STOPPED)
        body = CylinderPrimitive(pose=pose(z=0.5 * ROBOT_HEIGHT_M),
                                 size=Vector3(x=ROBOT_DIAMETER_M, y=ROBOT_DIAMETER_M, z=ROBOT_HEIGHT_M),
                                 bottom_scale=1.0, top_scale=1.0, color=color(rgb, 0.6))
        heading = ArrowPrimitive(pose=pose(z=ROBOT_HEIGHT_M + 0.01), shaft_length=0.7 * length, shaft_diameter=0.03,
                                 head_length=0.3 * length, head_diameter=0.07, color=color(rgb))
        label = TextPrimitive(pose=pose(z=ROBOT_HEIGHT_M + 0.15), billboard=True, font_size=14.0,
                              scale_invariant=True, color=color((1.0, 1.0, 1.0)), text=robot_id)
        entities.append(entity(t_ns, f"robot/{robot_id}", robot_id, {"role": role, "stopped": str(still).lower()},
                               cylinders=[body], arrows=[heading], texts=[label], frame_locked=True))
    return SceneUpdate(entities=entities)


def leaders_outline(points: np.ndarray) -> tuple[np.ndarray, bool]:
    """The leaders' hull as drawn: its vertices and whether it is a polygon (False: the
    points themselves, on a line, one point, or not all measured)."""
    if not np.isfinite(points).all():
        return points, False
    return hull_outline(points)


def reference_update(t_ns: int, path: np.ndarray, arena: np.ndarray | None = None) -> SceneUpdate:
    """The planned reference trajectory m(t) as a line (k×2, m), and the arena's outline
    (the geofence) when the fleet has one."""
    entities = [entity(t_ns, "reference_path", lines=[line(path, (0.1, 0.8, 0.2), thickness=0.01)])]
    if arena is not None and len(arena):
        entities.append(entity(t_ns, "arena", lines=[line(arena, (0.8, 0.8, 0.8), loop=True, thickness=0.02)]))
    return SceneUpdate(entities=entities)


def arena_outline(fleet: Any) -> np.ndarray | None:
    """The geofence's outline (k×2, m), or None when the fleet has none."""
    fence = getattr(fleet.safety, "geofence", None)
    if fence is None:
        return None
    if fence.polygon is not None:
        return np.array(fence.polygon, dtype=float)
    (x0, y0), (x1, y1) = fence.min, fence.max
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


# ------------------------------------------------------------------ the per-tick view


def sphere(at: Sequence[float], size: float, rgb: Sequence[float], a: float) -> SpherePrimitive:
    """A sphere of diameter ``size`` (m) at a point (x, y) of the plane."""
    return SpherePrimitive(pose=pose(at[0], at[1]), size=Vector3(x=size, y=size, z=size), color=color(rgb, a))


def scene_update(t_ns: int, roles: Sequence[str], hull: np.ndarray, loop: bool, target: np.ndarray,
                 ref_p: Sequence[float]) -> SceneUpdate:
    """The leaders' hull (a line through its vertices, closed if ``loop``), every robot's
    target (a small sphere) and the reference point m(t), all m."""
    targets = [sphere(p, _TARGET_SIZE_M, ROLE_COLORS.get(role, ROLE_COLORS["follower"]), 0.8)
               for p, role in zip(target, roles)]
    return SceneUpdate(entities=[
        entity(t_ns, "leaders_hull", lines=[line(hull, ROLE_COLORS["leader"], loop=loop)]),
        entity(t_ns, "targets", spheres=targets),
        entity(t_ns, "reference", spheres=[sphere(ref_p, 0.08, (0.1, 0.8, 0.2), 1.0)])])


class ViewEncoder:
    """The per-tick Foxglove view of a fleet, encoded from templates of its SDK messages
    (:class:`~fleetctl.sinks.protobuf.Template`): one each, and for the scene one per hull
    shape (its vertex count varies with the formation)."""

    def __init__(self, ids: Sequence[str], roles: Sequence[str]):
        self.ids, self.roles = tuple(ids), tuple(roles)
        self.leaders = [k for k, r in enumerate(roles) if r != "follower"]
        self.templates: dict[tuple, Template] = {}
        self._times: tuple[list, np.ndarray] = ([], stamps([]))  # the last ticks' timestamps: shared

    def frame_transforms(self, t_ns: Sequence[int], poses: np.ndarray) -> list[bytes]:
        """world → one frame per robot, for each tick of ``t_ns`` (``poses``: k×n×3)."""
        def build(d: np.ndarray, t: int) -> FrameTransforms:
            return FrameTransforms(transforms=[
                FrameTransform(timestamp=timestamp(t), parent_frame_id=WORLD_FRAME, child_frame_id=rid,
                               translation=Vector3(x=x, y=y, z=0.0), rotation=Quaternion(x=0.0, y=0.0, z=qz, w=qw))
                for rid, (x, y, qz, qw) in zip(self.ids, d.reshape(-1, 4))])

        return self._encode(t_ns, [("tf",)] * len(t_ns), _planar(poses[..., :2], poses[..., 2]), lambda _: build)

    def poses_in_frame(self, t_ns: Sequence[int], front: np.ndarray, theta: np.ndarray) -> list[bytes]:
        """Every robot's front point (k×n×2, m) with its heading (k×n), fleet order, for each tick."""
        def build(d: np.ndarray, t: int) -> PosesInFrame:
            return PosesInFrame(timestamp=timestamp(t), frame_id=WORLD_FRAME,
                                poses=[pose(x, y, zw=(qz, qw)) for x, y, qz, qw in d.reshape(-1, 4)])

        return self._encode(t_ns, [("front",)] * len(t_ns), _planar(front, theta), lambda _: build)

    def scene_updates(self, t_ns: Sequence[int], front: np.ndarray, target: np.ndarray,
                      ref_p: np.ndarray) -> list[bytes]:
        """Each tick's scene (front, target: k×n×2 m; ref_p: k×2, m(t))."""
        hulls = [leaders_outline(f[self.leaders]) for f in front]
        values = [np.concatenate((np.ravel(h), np.ravel(target[i]), ref_p[i][:2])) for i, (h, _) in enumerate(hulls)]
        n = len(self.ids)

        def make(key: tuple):
            _, vertices, loop = key
            return lambda d, t: scene_update(t, self.roles, d[:2 * vertices].reshape(-1, 2), loop,
                                             d[2 * vertices:2 * (vertices + n)].reshape(-1, 2), d[-2:])

        return self._encode(t_ns, [("scene", len(h), loop) for h, loop in hulls], values, make)

    def _encode(self, t_ns: Sequence[int], keys: list[tuple], values: Any, make: Any) -> list[bytes]:
        """One message per tick, the ticks of one shape (``keys``) in one scatter:
        ``make(key)`` gives the shape's builder ``(doubles, t_ns) -> SDK message``."""
        if self._times[0] != list(t_ns):
            self._times = (list(t_ns), stamps(t_ns))
        times, out = self._times[1], [b""] * len(keys)
        for key in dict.fromkeys(keys):
            rows = [i for i, k in enumerate(keys) if k == key]
            d = values[rows] if isinstance(values, np.ndarray) else np.stack([values[i] for i in rows])
            if key not in self.templates:
                build = make(key)
                self.templates[key] = Template(lambda d, q, I, b, t: build(d, t).encode(),  # noqa: E741
                                               {"d": d.shape[1]}, stamped=True)
            for i, data in zip(rows, self.templates[key].rows(len(rows), d=d, stamps=times[rows])):
                out[i] = data
        return out


def _planar(xy: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """k×(n·4): each robot's x, y and the (z, w) of the rotation by θ about +z."""
    half = 0.5 * theta
    return np.concatenate((xy, np.sin(half)[..., None], np.cos(half)[..., None]), axis=-1).reshape(len(xy), -1)
