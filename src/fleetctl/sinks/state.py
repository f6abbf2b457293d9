"""The ``fleetctl.FleetState`` message: one tick as recorded and published (the contract
every recording, telemetry subscriber and replay reads)."""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson

from fleetctl.records import RunInfo, TickRecord
from fleetctl.sinks.protobuf import json_schema


def fleet_state(record: TickRecord, info: RunInfo) -> dict:
    """The ``fleetctl.FleetState`` message of a tick (the recording contract)."""
    robots = []
    for k, rid in enumerate(info.ids):
        robots.append(
            {
                "id": rid,
                "role": info.roles[k],
                "pose": {"x": float(record.pose[k, 0]), "y": float(record.pose[k, 1]), "theta": float(record.pose[k, 2])},
                "pose_valid": bool(record.pose_valid[k]),
                "front": _xy(record.front[k]),
                "target": _xy(record.target[k]),
                "nominal": _xy(record.nominal[k]),
                "repulsive": _xy(record.repulsive[k]),
                "u": _xy(record.u[k]),
                "v": float(record.v[k]),
                "w": float(record.w[k]),
                "saturated": bool(record.saturated[k]),
                "stopped": bool(record.stopped[k]),
            }
        )
    return {
        "t": record.t,
        "tick": record.tick,
        "reference": {
            "x": float(record.ref_p[0]),
            "y": float(record.ref_p[1]),
            "vx": float(record.ref_v[0]),
            "vy": float(record.ref_v[1]),
        },
        "robots": robots,
    }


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


def _xy(a: np.ndarray) -> dict:
    return {"x": float(a[0]), "y": float(a[1])}


#: JSON schema of ``/fleet/state`` messages, from the protobuf message they are recorded as
#: (one definition of the shape): a telemetry subscriber's JSON and a replay's decoded dicts.
FLEET_STATE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "fleetctl.FleetState",
    "description": "One control tick (SI units: m, m/s, rad, rad/s; control frame); a number that was not finite "
                   "is null in JSON",
    **json_schema("FleetState"),
}
