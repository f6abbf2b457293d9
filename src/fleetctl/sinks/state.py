"""The ``fleetctl.FleetState`` message: one tick as recorded and published (the contract
every recording, telemetry subscriber and replay reads)."""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson

from fleetctl.records import RunInfo, TickRecord
from fleetctl.sinks.protobuf import MESSAGES, json_schema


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
