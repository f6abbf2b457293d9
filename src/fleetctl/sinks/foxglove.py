"""Foxglove-native messages of a recording: JSON schemas and builders.

Foxglove opens an MCAP channel without a plugin when its schema is named as Foxglove
names it (``foxglove.FrameTransforms``, ``foxglove.SceneUpdate``, ``foxglove.PosesInFrame``,
``foxglove.Log``), its schema encoding is ``jsonschema`` and its messages are JSON. The
schemas below are written from Foxglove's documented message schemas (field names and
types as Foxglove defines them); we add ``required`` and ``additionalProperties: false``
so that a misspelt or missing field fails validation instead of being ignored by the app.

The control frame is planar: messages put it in the ``world`` frame at z = 0, with each
heading θ as a rotation about +z. Lengths in m, times as ``{sec, nsec}`` of the tick's
clock (host monotonic time, the recording's log time).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from fleetctl.control.geometry import hull_outline

#: The fixed frame every message is expressed in.
WORLD_FRAME = "world"
#: AmigoBot footprint drawn in the scene: diameter and height of its cylinder, m.
ROBOT_DIAMETER_M = 0.30
ROBOT_HEIGHT_M = 0.10

# ------------------------------------------------------------------ schema parts


def _object(title: str | None, properties: dict, description: str = "") -> dict:
    """A JSON-schema object whose every property is required and no other is allowed."""
    out: dict = {"type": "object", "properties": properties, "required": list(properties), "additionalProperties": False}
    if title:
        out["title"] = title
    if description:
        out["description"] = description
    return out


def _numbers(title: str, names: str) -> dict:
    return _object(title, {k: {"type": "number"} for k in names})


def _array(items: dict) -> dict:
    return {"type": "array", "items": items}


def _enum(title: str, names: Sequence[str]) -> dict:
    return {"title": title, "oneOf": [{"title": n, "const": k} for k, n in enumerate(names)]}


TIME = _object("time", {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}})
DURATION = _object("duration", {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}})
VECTOR3 = _numbers("foxglove.Vector3", "xyz")
POINT3 = _numbers("foxglove.Point3", "xyz")
QUATERNION = _numbers("foxglove.Quaternion", "xyzw")
COLOR = _numbers("foxglove.Color", "rgba")
POSE = _object("foxglove.Pose", {"position": VECTOR3, "orientation": QUATERNION})
KEY_VALUE = _object("foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}})
LINE_TYPE = _enum("foxglove.LineType", ("LINE_STRIP", "LINE_LOOP", "LINE_LIST"))
_NUM, _BOOL, _STR = {"type": "number"}, {"type": "boolean"}, {"type": "string"}

ARROW = _object("foxglove.ArrowPrimitive", {
    "pose": POSE, "shaft_length": _NUM, "shaft_diameter": _NUM, "head_length": _NUM, "head_diameter": _NUM,
    "color": COLOR,
})
CUBE = _object("foxglove.CubePrimitive", {"pose": POSE, "size": VECTOR3, "color": COLOR})
SPHERE = _object("foxglove.SpherePrimitive", {"pose": POSE, "size": VECTOR3, "color": COLOR})
CYLINDER = _object("foxglove.CylinderPrimitive", {
    "pose": POSE, "size": VECTOR3, "bottom_scale": _NUM, "top_scale": _NUM, "color": COLOR,
})
LINE = _object("foxglove.LinePrimitive", {
    "type": LINE_TYPE, "pose": POSE, "thickness": _NUM, "scale_invariant": _BOOL, "points": _array(POINT3),
    "color": COLOR, "colors": _array(COLOR), "indices": _array({"type": "integer", "minimum": 0}),
})
TRIANGLES = _object("foxglove.TriangleListPrimitive", {
    "pose": POSE, "points": _array(POINT3), "color": COLOR, "colors": _array(COLOR),
    "indices": _array({"type": "integer", "minimum": 0}),
})
TEXT = _object("foxglove.TextPrimitive", {
    "pose": POSE, "billboard": _BOOL, "font_size": _NUM, "scale_invariant": _BOOL, "color": COLOR, "text": _STR,
})
MODEL = _object("foxglove.ModelPrimitive", {
    "pose": POSE, "scale": VECTOR3, "color": COLOR, "override_color": _BOOL, "url": _STR, "media_type": _STR,
    "data": {"type": "string", "contentEncoding": "base64"},
})
#: The primitive lists of a scene entity, in Foxglove's order.
PRIMITIVES = {
    "arrows": ARROW, "cubes": CUBE, "spheres": SPHERE, "cylinders": CYLINDER, "lines": LINE,
    "triangles": TRIANGLES, "texts": TEXT, "models": MODEL,
}
SCENE_ENTITY = _object("foxglove.SceneEntity", {
    "timestamp": TIME, "frame_id": _STR, "id": _STR, "lifetime": DURATION, "frame_locked": _BOOL,
    "metadata": _array(KEY_VALUE), **{k: _array(v) for k, v in PRIMITIVES.items()},
})
SCENE_ENTITY_DELETION = _object("foxglove.SceneEntityDeletion", {
    "timestamp": TIME, "type": _enum("foxglove.SceneEntityDeletionType", ("MATCHING_ID", "ALL")), "id": _STR,
})
FRAME_TRANSFORM = _object("foxglove.FrameTransform", {
    "timestamp": TIME, "parent_frame_id": _STR, "child_frame_id": _STR, "translation": VECTOR3, "rotation": QUATERNION,
})

#: The top-level schemas, by the name Foxglove knows them by.
SCHEMAS: dict[str, dict] = {
    "foxglove.FrameTransforms": _object(
        "foxglove.FrameTransforms", {"transforms": _array(FRAME_TRANSFORM)}, "An array of FrameTransform messages"
    ),
    "foxglove.SceneUpdate": _object(
        "foxglove.SceneUpdate",
        {"deletions": _array(SCENE_ENTITY_DELETION), "entities": _array(SCENE_ENTITY)},
        "An update to the entities displayed in a 3D scene",
    ),
    "foxglove.PosesInFrame": _object(
        "foxglove.PosesInFrame", {"timestamp": TIME, "frame_id": _STR, "poses": _array(POSE)},
        "An array of timestamped poses for an object or reference frame in 3D space",
    ),
    "foxglove.Log": _object(
        "foxglove.Log",
        {
            "timestamp": TIME,
            "level": _enum("foxglove.LogLevel", ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL")),
            "message": _STR, "name": _STR, "file": _STR, "line": {"type": "integer", "minimum": 0},
        },
        "A log message",
    ),
}

# ------------------------------------------------------------------ message parts

#: Role colours (r, g, b): main leader red, secondary leaders orange, followers blue.
ROLE_COLORS = {"main_leader": (0.85, 0.15, 0.15), "leader": (0.95, 0.55, 0.10), "follower": (0.15, 0.45, 0.85)}
_STOPPED = (0.5, 0.5, 0.5)
_LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4, "critical": 5, "fatal": 5}


def timestamp(t_ns: int) -> dict:
    """Foxglove ``time`` of a clock time in ns (clamped at 0: Foxglove times are unsigned)."""
    sec, nsec = divmod(max(0, int(t_ns)), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def yaw(theta: float) -> dict:
    """The quaternion of a rotation by θ (rad) about +z."""
    return {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * theta), "w": math.cos(0.5 * theta)}


def pose(x: float, y: float, theta: float = 0.0, z: float = 0.0) -> dict:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": yaw(theta)}


def color(rgb: Sequence[float], a: float = 1.0) -> dict:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}


def point(x: float, y: float, z: float = 0.0) -> dict:
    return {"x": x, "y": y, "z": z}


def entity(t_ns: int, entity_id: str, metadata: dict[str, str] | None = None, **primitives: list) -> dict:
    """A world-frame scene entity holding ``primitives`` (every other list empty)."""
    out = {
        "timestamp": timestamp(t_ns),
        "frame_id": WORLD_FRAME,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},  # until replaced
        "frame_locked": False,
        "metadata": [{"key": k, "value": v} for k, v in (metadata or {}).items()],
    }
    for name in PRIMITIVES:
        out[name] = primitives.pop(name, [])
    if primitives:
        raise ValueError(f"unknown primitive lists: {sorted(primitives)}")
    return out


def line(points: np.ndarray, rgb: Sequence[float], loop: bool = False, thickness: float = 0.02) -> dict:
    """A line through planar ``points`` (k×2, m); ``thickness`` in m."""
    return {
        "type": 1 if loop else 0,
        "pose": pose(0.0, 0.0),
        "thickness": thickness,
        "scale_invariant": False,
        "points": [point(x, y) for x, y in _planar(points)],
        "color": color(rgb),
        "colors": [],
        "indices": [],
    }


# ------------------------------------------------------------------ messages
#
# Visual channels carry positions rounded to 0.1 mm and quaternions to 1e-6: invisible in
# a 3-D view, and it halves the cost of writing floats as JSON. The exact values are in
# the fleetctl channels.

_POS_DECIMALS, _QUAT_DECIMALS = 4, 6


def _planar(xy: np.ndarray) -> list[list[float]]:
    """Rows of (x, y) rounded for display, as Python floats."""
    return np.round(np.asarray(xy, dtype=float), _POS_DECIMALS).tolist()


def _yaws(theta: np.ndarray) -> list[list[float]]:
    """Rows of (z, w): the quaternions of rotations by θ about +z."""
    half = 0.5 * np.asarray(theta, dtype=float)
    return np.round(np.stack([np.sin(half), np.cos(half)], axis=-1), _QUAT_DECIMALS).tolist()


def _pose(xy: Sequence[float], zw: Sequence[float] = (0.0, 1.0), z: float = 0.0) -> dict:
    return {"position": {"x": xy[0], "y": xy[1], "z": z}, "orientation": {"x": 0.0, "y": 0.0, "z": zw[0], "w": zw[1]}}


def frame_transforms(t_ns: int, ids: Sequence[str], poses: np.ndarray) -> dict:
    """``foxglove.FrameTransforms``: world → one frame per robot (wheel-axis point, heading)."""
    stamp = timestamp(t_ns)
    return {
        "transforms": [
            {
                "timestamp": stamp,
                "parent_frame_id": WORLD_FRAME,
                "child_frame_id": rid,
                "translation": {"x": xy[0], "y": xy[1], "z": 0.0},
                "rotation": {"x": 0.0, "y": 0.0, "z": zw[0], "w": zw[1]},
            }
            for rid, xy, zw in zip(ids, _planar(poses[:, :2]), _yaws(poses[:, 2]))
        ]
    }


def poses_in_frame(t_ns: int, front: np.ndarray, theta: np.ndarray) -> dict:
    """``foxglove.PosesInFrame``: every robot's front point (m) with its heading, fleet order."""
    return {
        "timestamp": timestamp(t_ns),
        "frame_id": WORLD_FRAME,
        "poses": [_pose(xy, zw) for xy, zw in zip(_planar(front), _yaws(theta))],
    }


def log(t_ns: int, level: str, message: str, name: str = "fleetctl") -> dict:
    """``foxglove.Log`` of a message; ``level`` as in :class:`fleetctl.sinks.base.Event`."""
    return {
        "timestamp": timestamp(t_ns),
        "level": _LOG_LEVELS.get(level.lower(), 0),
        "message": message,
        "name": name,
        "file": "",
        "line": 0,
    }


def robot_entity(t_ns: int, robot_id: str, role: str, l: float, stopped: bool) -> dict:
    """A robot drawn in its own frame (which ``frame_transforms`` moves): a cylinder (its
    footprint), an arrow from the wheel axis to the front point (length l, m) and its
    name. Grey when stopped."""
    rgb = _STOPPED if stopped else ROLE_COLORS.get(role, _STOPPED)
    body = {
        "pose": pose(0.0, 0.0, 0.0, 0.5 * ROBOT_HEIGHT_M),
        "size": point(ROBOT_DIAMETER_M, ROBOT_DIAMETER_M, ROBOT_HEIGHT_M),
        "bottom_scale": 1.0, "top_scale": 1.0, "color": color(rgb, 0.6),
    }
    heading = {
        "pose": pose(0.0, 0.0, 0.0, ROBOT_HEIGHT_M + 0.01), "shaft_length": 0.7 * l, "shaft_diameter": 0.03,
        "head_length": 0.3 * l, "head_diameter": 0.07, "color": color(rgb),
    }
    label = {
        "pose": pose(0.0, 0.0, 0.0, ROBOT_HEIGHT_M + 0.15), "billboard": True, "font_size": 14.0,
        "scale_invariant": True, "color": color((1.0, 1.0, 1.0)), "text": robot_id,
    }
    out = entity(t_ns, f"robot/{robot_id}", {"role": role, "stopped": str(stopped).lower()},
                 cylinders=[body], arrows=[heading], texts=[label])
    out["frame_id"], out["frame_locked"] = robot_id, True
    return out


def robots_update(
    t_ns: int, ids: Sequence[str], roles: Sequence[str], l: Sequence[float], stopped: Sequence[bool]
) -> dict:
    """``foxglove.SceneUpdate`` of every robot (frame-locked: sent again only when a robot
    stops or resumes, and now and then so that a seek finds it)."""
    return {
        "deletions": [],
        "entities": [robot_entity(t_ns, i, r, float(lk), bool(s)) for i, r, lk, s in zip(ids, roles, l, stopped)],
    }




def scene_update(t_ns: int, roles: Sequence[str], front: np.ndarray, target: np.ndarray, ref_p: np.ndarray) -> dict:
    """``foxglove.SceneUpdate`` of one tick: the leaders' hull (a closed line through their
    front points), every robot's target (a small sphere) and the reference point m(t)."""
    leaders = [k for k, r in enumerate(roles) if r != "follower"]
    hull, polygon = hull_outline(front[leaders])
    size = point(0.05, 0.05, 0.05)
    colors = {r: color(c, 0.8) for r, c in ROLE_COLORS.items()}
    targets = [{"pose": _pose(xy), "size": size, "color": colors.get(r, colors["follower"])}
               for xy, r in zip(_planar(target), roles)]
    ref = _planar(ref_p[None, :])[0]
    return {
        "deletions": [],
        "entities": [
            entity(t_ns, "leaders_hull", lines=[line(hull, (0.95, 0.55, 0.10), loop=polygon)]),
            entity(t_ns, "targets", spheres=targets),
            entity(t_ns, "reference", spheres=[{"pose": _pose(ref), "size": point(0.08, 0.08, 0.08),
                                                 "color": color((0.1, 0.8, 0.2))}]),
        ],
    }


def reference_update(t_ns: int, path: np.ndarray) -> dict:
    """``foxglove.SceneUpdate`` holding the planned reference trajectory m(t) as a line (k×2, m)."""
    return {"deletions": [], "entities": [entity(t_ns, "reference_path", lines=[line(path, (0.1, 0.8, 0.2), thickness=0.01)])]}
