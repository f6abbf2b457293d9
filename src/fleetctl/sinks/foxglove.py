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
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from fleetctl.control.geometry import hull_outline
from fleetctl.sinks.protobuf import Layout, timestamp_body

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


def robot_entity(t_ns: int, robot_id: str, role: str, l: float, stopped: bool) -> SceneEntity:
    """A robot drawn in its own frame (which ``frame_transforms`` moves): a cylinder (its
    footprint), an arrow from the wheel axis to the front point (length l, m) and its
    name. Grey when stopped."""
    rgb = _STOPPED if stopped else ROLE_COLORS.get(role, _STOPPED)
    body = CylinderPrimitive(pose=pose(z=0.5 * ROBOT_HEIGHT_M),
                             size=Vector3(x=ROBOT_DIAMETER_M, y=ROBOT_DIAMETER_M, z=ROBOT_HEIGHT_M),
                             bottom_scale=1.0, top_scale=1.0, color=color(rgb, 0.6))
    heading = ArrowPrimitive(pose=pose(z=ROBOT_HEIGHT_M + 0.01), shaft_length=0.7 * l, shaft_diameter=0.03,
                             head_length=0.3 * l, head_diameter=0.07, color=color(rgb))
    label = TextPrimitive(pose=pose(z=ROBOT_HEIGHT_M + 0.15), billboard=True, font_size=14.0, scale_invariant=True,
                          color=color((1.0, 1.0, 1.0)), text=robot_id)
    out = entity(t_ns, f"robot/{robot_id}", robot_id, {"role": role, "stopped": str(stopped).lower()},
                 cylinders=[body], arrows=[heading], texts=[label], frame_locked=True)
    return out


def robots_update(t_ns: int, ids: Sequence[str], roles: Sequence[str], l: Sequence[float],
                  stopped: Sequence[bool]) -> SceneUpdate:
    """Every robot (frame-locked: sent again only when a robot stops or resumes, and now
    and then so that a seek or a late viewer finds it)."""
    return SceneUpdate(entities=[robot_entity(t_ns, i, r, float(lk), bool(s))
                                 for i, r, lk, s in zip(ids, roles, l, stopped)])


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


# ------------------------------------------------------------------ the per-robot messages, encoded


class TransformLayouts:
    """``foxglove.FrameTransforms`` and ``foxglove.PosesInFrame`` of a fleet, encoded from
    fixed layouts (:mod:`fleetctl.sinks.protobuf`) with the SDK's own schemas: their shape
    is constant for a run but for the timestamp's length, so a message is one scatter of
    its doubles, a fraction of building the SDK's objects robot by robot."""

    def __init__(self, ids: Sequence[str]):
        self.ids = tuple(ids)
        self._tf: dict[int, Any] = {}
        self._front: dict[int, Any] = {}

    @staticmethod
    def _vector(k: int) -> Layout:
        return Layout().doubles(*(None,) * k)

    def _tf_encoder(self, width: int):
        out = Layout()
        for rid in self.ids:
            out.message(1, Layout().message(1, Layout().raw(width)).string(2, WORLD_FRAME).string(3, rid)
                        .message(4, self._vector(3)).message(5, self._vector(4)))
        return out.encoder()

    def _front_encoder(self, width: int):
        out = Layout().message(1, Layout().raw(width)).string(2, WORLD_FRAME)
        for _ in self.ids:
            out.message(3, Layout().message(1, self._vector(3)).message(2, self._vector(4)))
        return out.encoder()

    def frame_transforms(self, t_ns: Sequence[int], poses: np.ndarray) -> list[bytes]:
        """world → one frame per robot (wheel-axis point, heading), for each tick of
        ``t_ns`` (``poses``: k×n×3)."""
        v = np.zeros((len(t_ns), len(self.ids), 7))  # translation x, y, z; rotation x, y, z, w
        v[..., 0:2], v[..., 5], v[..., 6] = poses[..., :2], np.sin(0.5 * poses[..., 2]), np.cos(0.5 * poses[..., 2])
        return self._encode(self._tf, self._tf_encoder, t_ns, v)

    def poses_in_frame(self, t_ns: Sequence[int], front: np.ndarray, theta: np.ndarray) -> list[bytes]:
        """Every robot's front point (m) with its heading, fleet order, for each tick of
        ``t_ns`` (``front``: k×n×2, ``theta``: k×n)."""
        v = np.zeros((len(t_ns), len(self.ids), 7))  # position x, y, z; orientation x, y, z, w
        v[..., 0:2], v[..., 5], v[..., 6] = front, np.sin(0.5 * theta), np.cos(0.5 * theta)
        return self._encode(self._front, self._front_encoder, t_ns, v)

    def _encode(self, encoders: dict, make: Any, t_ns: Sequence[int], values: np.ndarray) -> list[bytes]:
        stamps = [timestamp_body(t) for t in t_ns]
        return _grouped([(len(stamp),) for stamp in stamps], encoders, make,
                        lambda rows: {"d": values[rows], "r": _stamp_rows(stamps, rows)})


def _grouped(keys: list[tuple], encoders: dict, make: Any, arguments: Any) -> list[bytes]:
    """One message per tick, the ticks of one key (timestamp length, shape) in one scatter:
    ``make(*key)`` builds a key's encoder once, ``arguments(rows)`` gives its rows' numbers."""
    out: list[bytes] = [b""] * len(keys)
    for key in dict.fromkeys(keys):
        rows = [i for i, k in enumerate(keys) if k == key]
        if key not in encoders:
            encoders[key] = make(*key)
        for i, row in zip(rows, encoders[key].rows(len(rows), **arguments(rows))):
            out[i] = row.tobytes()
    return out


def _stamp_rows(stamps: list[bytes], rows: list[int]) -> np.ndarray:
    """The timestamps of these rows (all of one length), one per row."""
    return np.frombuffer(b"".join(stamps[i] for i in rows), dtype=np.uint8).reshape(len(rows), -1)


class SceneLayouts:
    """``foxglove.SceneUpdate`` of a tick, encoded from fixed layouts with the SDK's
    schema: the leaders' hull (a closed line through their front points), every robot's
    target (a small sphere) and the reference point m(t). A layout per timestamp length
    and hull shape (the hull's vertex count varies with the formation)."""

    def __init__(self, roles: Sequence[str]):
        self.roles = tuple(roles)
        self.leaders = [k for k, r in enumerate(roles) if r != "follower"]
        self._encoders: dict[tuple, Any] = {}

    def _encoder(self, width: int, vertices: int, loop: bool):
        def entity_head(entity_id: str) -> Layout:  # timestamp, frame, id
            return Layout().message(1, Layout().raw(width)).string(2, WORLD_FRAME).string(3, entity_id)

        def sphere(size: float, rgba: Sequence[float]) -> Layout:  # at a point of the plane
            at = Layout().message(1, Layout().doubles(None, None, 0.0)).message(2, Layout().doubles(0.0, 0.0, 0.0, 1.0))
            return Layout().message(1, at).message(2, Layout().doubles(size, size, size)).message(3, Layout().doubles(*rgba))

        origin = Layout().message(1, Layout().doubles(0.0, 0.0, 0.0)).message(2, Layout().doubles(0.0, 0.0, 0.0, 1.0))
        hull = Layout().enum(1, int(LinePrimitiveLineType.LineLoop if loop else LinePrimitiveLineType.LineStrip))
        hull.message(2, origin).constant(3, 0.02)
        for _ in range(vertices):
            hull.message(5, Layout().doubles(None, None, 0.0))
        hull.message(6, Layout().doubles(*ROLE_COLORS["leader"], 1.0))
        targets = entity_head("targets")
        for role in self.roles:
            targets.message(9, sphere(_TARGET_SIZE_M, (*ROLE_COLORS.get(role, ROLE_COLORS["follower"]), 0.8)))
        reference = entity_head("reference").message(9, sphere(0.08, (0.1, 0.8, 0.2, 1.0)))
        scene = Layout().message(2, entity_head("leaders_hull").message(11, hull)).message(2, targets)
        return scene.message(2, reference).encoder()

    def scene_updates(self, t_ns: Sequence[int], front: np.ndarray, target: np.ndarray,
                      ref_p: np.ndarray) -> list[bytes]:
        """Each tick's scene (front, target: k×n×2 m; ref_p: k×2, m(t))."""
        hulls = [leaders_outline(f[self.leaders]) for f in front]
        stamps = [timestamp_body(t) for t in t_ns]
        keys = [(len(stamp), len(hull), loop) for stamp, (hull, loop) in zip(stamps, hulls)]

        def arguments(rows: list[int]) -> dict:
            numbers = [np.concatenate((np.ravel(hulls[i][0]), np.ravel(target[i]), ref_p[i][:2])) for i in rows]
            return {"d": np.stack(numbers), "r": _stamp_rows(stamps, rows)}

        return _grouped(keys, self._encoders, self._encoder, arguments)
