"""The recording's channels: their topics and schemas, the ``fleetctl.FleetState`` message
of a tick, the JSON of the rarer fleetctl channels, the attachments (the contract a
recording, telemetry, the live view and replay share)."""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson

from fleetctl.records import RunInfo, TickRecord
from fleetctl.sinks.protobuf import MESSAGES, json_schema

STATE_TOPIC = "/fleet/state"
POSES_TOPIC = "/fleet/poses"
TIMING_TOPIC = "/fleet/timing"
METRICS_TOPIC = "/fleet/metrics"
STATUS_TOPIC = "/fleet/status"
EVENTS_TOPIC = "/fleet/events"
LOG_TOPIC = "/fleet/log"
TF_TOPIC = "/fleet/tf"
SCENE_TOPIC = "/fleet/scene"
ROBOTS_TOPIC = "/fleet/scene/robots"
REFERENCE_TOPIC = "/fleet/scene/reference"
FRONT_TOPIC = "/fleet/front_points"

#: The attachments: the fleet file as loaded, and the validated config (limits overrides applied).
FLEET_YAML = "fleet.yaml"
FLEET_RESOLVED = "fleet.resolved.json"

#: The fleetctl messages in JSON: message → its fields (name, JSON type, description; a
#: leading ``*`` repeats it, a trailing ``?`` allows null; a type named here is a message).
JSON_MESSAGES: dict[str, tuple[tuple[str, str, str], ...]] = {
    "Event": (("t", "number", "s since the run's first tick"),
              ("tick", "integer", "the tick during which it happened (ticks run: after the last)"),
              ("kind", "string", ""), ("reason", "string", ""),
              ("cause", "string?", "the typed reason (a hold, or why the run ended)"),
              ("*robots", "string", ""), ("level", "string", ""), ("data", "object", "")),
    "Metrics": (("t", "number", "s since start"), ("tick", "integer", ""),
                ("min_distance", "number", "smallest front-point distance of any pair, m"),
                ("min_pair", "string", "the pair at that distance, 'Ri–Rj'"), ("*robots", "RobotMetrics", "")),
    "RobotMetrics": (("id", "string", ""),
                     ("error", "number", "‖front − target‖, m (the main leader's: tracking)"),
                     ("nearest", "number", "distance to the nearest other front point, m"),
                     ("speed", "number", "‖u‖, m/s")),
    "Status": (("t", "number", "s since start"), ("tick", "integer", ""), ("*links", "Link", ""),
               ("source", "object", "the pose source's counters")),
    "Link": (("id", "string", ""), ("connected", "boolean", ""), ("lost", "boolean", ""),
             ("link_age_s", "number?", "s since the robot's last message (null: never)"),
             ("odometry", "Odometry?", "the robot's odometry frame"), ("wheel_velocities", "Wheels?", ""),
             ("battery_v", "number?", "V"), ("stalled", "boolean", ""), ("motors_enabled", "boolean", ""),
             ("detail", "string", "")),
    "Odometry": (("x", "number", "m"), ("y", "number", "m"), ("theta", "number", "rad")),
    "Wheels": (("left", "number", "m/s"), ("right", "number", "m/s")),
}


def _json_channel(name: str) -> tuple[str, dict]:
    return f"fleetctl.{name}", {"title": f"fleetctl.{name}", **json_schema(name, JSON_MESSAGES)}


#: topic → protobuf message of the per-tick channels (schema: :mod:`fleetctl.sinks.protobuf`).
PROTOBUF_CHANNELS: dict[str, str] = {
    STATE_TOPIC: "fleetctl.FleetState",
    POSES_TOPIC: "fleetctl.PoseFrame",
    TIMING_TOPIC: "fleetctl.LoopTiming",
}

#: topic → (schema name, JSON schema) of the fleetctl channels in JSON.
JSON_CHANNELS: dict[str, tuple[str, dict]] = {
    METRICS_TOPIC: _json_channel("Metrics"), STATUS_TOPIC: _json_channel("Status"), EVENTS_TOPIC: _json_channel("Event"),
}

#: topic → Foxglove's own schema (protobuf, with the schema the SDK ships).
FOXGLOVE_CHANNELS: dict[str, str] = {
    LOG_TOPIC: "foxglove.Log",
    TF_TOPIC: "foxglove.FrameTransforms",
    FRONT_TOPIC: "foxglove.PosesInFrame",
    SCENE_TOPIC: "foxglove.SceneUpdate",
    ROBOTS_TOPIC: "foxglove.SceneUpdate",
    REFERENCE_TOPIC: "foxglove.SceneUpdate",
}

#: topic → schema name, every channel.
CHANNELS: dict[str, str] = PROTOBUF_CHANNELS | {t: name for t, (name, _) in JSON_CHANNELS.items()} | FOXGLOVE_CHANNELS


def fleet_state(record: TickRecord, info: RunInfo) -> dict:
    """The ``fleetctl.FleetState`` message of a tick (the recording contract): each robot's
    fields named, ordered and shaped as :data:`~fleetctl.sinks.protobuf.MESSAGES` declares
    them, read from the record's arrays of the same names."""
    robots = [{"id": rid, "role": role} for rid, role in zip(info.ids, info.roles)]
    for name, kind, _ in MESSAGES["Robot"][2:]:
        parts = [part for part, _, _ in MESSAGES.get(kind, ())]
        for robot, value in zip(robots, np.asarray(getattr(record, name)).tolist()):
            robot[name] = dict(zip(parts, value)) if parts else value
    reference = [*np.asarray(record.ref_p[:2]).tolist(), *np.asarray(record.ref_v[:2]).tolist()]
    return {"t": record.t, "tick": record.tick, "reference": dict(zip(("x", "y", "vx", "vy"), reference)),
            "robots": robots}


def json_value(obj: Any) -> Any:
    """``default`` of ``json.dumps`` and ``orjson.dumps``: numpy values, arrays, sets,
    tuples, else the object's ``str``."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (set, tuple)):
        return list(obj)
    return str(obj)


def dumps(message: Any) -> bytes:
    """JSON of a message (orjson: a float as its shortest repr, a non-finite one as null;
    numpy values, sets and other objects through :func:`json_value`, so a float32 is
    written as the double it is, as ``json.dumps`` did)."""
    return orjson.dumps(message, default=json_value, option=orjson.OPT_NON_STR_KEYS)


#: JSON schema of ``/fleet/state`` messages, from the protobuf message they are recorded as
#: (one definition of the shape): a telemetry subscriber's JSON and a replay's decoded dicts.
FLEET_STATE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "fleetctl.FleetState",
    "description": "One control tick (SI units: m, m/s, rad, rad/s; control frame); a number that was not finite "
                   "is null in JSON",
    **json_schema("FleetState"),
}
