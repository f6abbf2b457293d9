"""The recording's channels: their topics and schemas, the JSON schemas of the rarer
fleetctl channels, the attachments (the contract a recording, the live view and replay share)."""

from __future__ import annotations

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

_NUM, _INT, _STR, _BOOL = {"type": "number"}, {"type": "integer"}, {"type": "string"}, {"type": "boolean"}

EVENT_SCHEMA = {
    "title": "fleetctl.Event",
    "type": "object",
    "required": ["t", "tick", "kind", "reason", "robots", "level"],
    "properties": {
        "t": {"type": "number", "description": "s since the run's first tick"},
        "tick": {"type": "integer", "description": "the tick during which it happened (ticks run: after the last)"},
        "kind": _STR,
        "reason": _STR,
        "cause": {"type": ["string", "null"], "description": "the typed reason (a hold, or why the run ended)"},
        "robots": {"type": "array", "items": _STR},
        "level": _STR,
        "data": {"type": "object"},
    },
}

METRICS_SCHEMA = {
    "title": "fleetctl.Metrics",
    "description": "What the plots of a session show, derived from the tick's state (m)",
    "type": "object",
    "required": ["t", "tick", "min_distance", "min_pair", "robots"],
    "properties": {
        "t": {"type": "number", "description": "s since start"},
        "tick": _INT,
        "min_distance": {"type": "number", "description": "smallest front-point distance of any pair, m"},
        "min_pair": {"type": "string", "description": "the pair at that distance, 'Ri–Rj'"},
        "robots": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["id", "error", "nearest", "speed"],
                "properties": {
                    "id": _STR,
                    "error": {"type": "number", "description": "‖front − target‖, m (the main leader's: tracking)"},
                    "nearest": {"type": "number", "description": "distance to the nearest other front point, m"},
                    "speed": {"type": "number", "description": "‖u‖, m/s"},
                },
            },
        },
    },
}

_LINK = {
    "type": "object",
    "required": ["id", "connected", "lost", "link_age_s", "odometry", "wheel_velocities", "battery_v", "stalled",
                 "motors_enabled", "detail"],
    "properties": {
        "id": _STR,
        "connected": _BOOL,
        "lost": _BOOL,
        "link_age_s": {"type": ["number", "null"], "description": "s since the robot's last message (null: never)"},
        "odometry": {"type": ["object", "null"], "description": "x, y (m), theta (rad), the robot's odometry frame"},
        "wheel_velocities": {"type": ["object", "null"], "description": "left, right, m/s"},
        "battery_v": {"type": ["number", "null"], "description": "V"},
        "stalled": _BOOL,
        "motors_enabled": _BOOL,
        "detail": _STR,
    },
}

STATUS_SCHEMA = {
    "title": "fleetctl.Status",
    "type": "object",
    "required": ["t", "tick", "links", "source"],
    "properties": {
        "t": {"type": "number", "description": "s since start"},
        "tick": _INT,
        "links": {"type": "array", "items": _LINK},
        "source": {"type": "object", "description": "the pose source's counters"},
    },
}

#: topic → protobuf message of the per-tick channels (schema: :mod:`fleetctl.sinks.protobuf`).
PROTOBUF_CHANNELS: dict[str, str] = {
    STATE_TOPIC: "fleetctl.FleetState",
    POSES_TOPIC: "fleetctl.PoseFrame",
    TIMING_TOPIC: "fleetctl.LoopTiming",
}

#: topic → (schema name, JSON schema) of the fleetctl channels in JSON.
JSON_CHANNELS: dict[str, tuple[str, dict]] = {
    METRICS_TOPIC: ("fleetctl.Metrics", METRICS_SCHEMA),
    STATUS_TOPIC: ("fleetctl.Status", STATUS_SCHEMA),
    EVENTS_TOPIC: ("fleetctl.Event", EVENT_SCHEMA),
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
