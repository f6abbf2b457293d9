"""A recording read back as per-tick arrays, for the audit.

    rec = read_recording("logs/2026-12-12T10-31-02.mcap")   # fleetctl.sinks.reading, the one reader
    series(rec).front                   # every tick's front points (ticks × n × 2)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetctl.records import RunInfo
from fleetctl.sinks.reading import Recording
from fleetctl.sinks.schemas import FLEET_YAML


@dataclass
class Series:
    """Per-tick arrays of a recording (T ticks, N robots; m, m/s, rad/s, s)."""

    ids: tuple[str, ...]
    roles: tuple[str, ...]
    tick: np.ndarray  # T
    t: np.ndarray  # T, s since start
    pose: np.ndarray  # T×N×3
    front: np.ndarray  # T×N×2
    target: np.ndarray
    nominal: np.ndarray
    repulsive: np.ndarray
    u: np.ndarray
    v: np.ndarray  # T×N
    w: np.ndarray
    saturated: np.ndarray
    stopped: np.ndarray
    pose_valid: np.ndarray
    ref: np.ndarray  # T×4: m (x, y), ṁ (x, y)
    t_ns: np.ndarray  # T, deadlines
    now_ns: np.ndarray  # T, tick starts
    lateness_s: np.ndarray
    compute_s: np.ndarray
    frame_age_s: np.ndarray  # T: the age of the pose frame each tick used (NaN: none recorded)


def series(rec: Recording) -> Series:
    """The recording's ticks as arrays (ticks in order; missing ones are absent)."""
    states = [rec.states[k] for k in rec.ticks]
    timing = [rec.timing[k] for k in rec.ticks]

    def xy(key: str) -> np.ndarray:
        return np.array([[(r[key]["x"], r[key]["y"]) for r in s["robots"]] for s in states], dtype=float)

    def per(key: str, dtype=float) -> np.ndarray:
        return np.array([[r[key] for r in s["robots"]] for s in states], dtype=dtype)

    pose = np.array([[(r["pose"]["x"], r["pose"]["y"], r["pose"]["theta"]) for r in s["robots"]] for s in states])
    ref = np.array([[s["reference"][k] for k in ("x", "y", "vx", "vy")] for s in states], dtype=float)
    return Series(
        ids=rec.ids, roles=rec.roles,
        tick=np.array(rec.ticks), t=np.array([s["t"] for s in states], dtype=float),
        pose=pose, front=xy("front"), target=xy("target"), nominal=xy("nominal"), repulsive=xy("repulsive"),
        u=xy("u"), v=per("v"), w=per("w"), saturated=per("saturated", bool), stopped=per("stopped", bool),
        pose_valid=per("pose_valid", bool), ref=ref,
        t_ns=np.array([m["t_ns"] for m in timing], dtype=np.int64),
        now_ns=np.array([m["now_ns"] for m in timing], dtype=np.int64),
        lateness_s=np.array([m["lateness_s"] for m in timing], dtype=float),
        compute_s=np.array([m["compute_s"] for m in timing], dtype=float),
        frame_age_s=np.array([_frame_age(rec.frames.get(k), m["now_ns"]) for k, m in zip(rec.ticks, timing)]),
    )


def _frame_age(frame: dict | None, now_ns: int) -> float:
    """s from the capture of a tick's frame to the tick's start (NaN if none recorded)."""
    if frame is None or frame.get("capture_ns") is None:
        return math.nan
    return (now_ns - int(frame["capture_ns"])) * 1e-9


def run_info(rec: Recording) -> RunInfo:
    """The RunInfo of the recorded run, rebuilt from its metadata and config."""
    meta, fleet = rec.run_metadata, rec.fleet
    return RunInfo(
        fleet=fleet,
        fleet_text=rec.attachments.get(FLEET_YAML, b"").decode(),
        ids=rec.ids,
        roles=rec.roles,
        pose_source=meta.get("pose_source", "?"),
        robot_link=meta.get("robot_link", "?"),
        dry_run=meta.get("dry_run") == "true",
        start_ns=int(meta.get("start_ns", rec.timing[rec.ticks[0]]["t_ns"])),
        period_s=1.0 / fleet.rate_hz,
        realtime=meta.get("realtime") == "true",  # not recorded before: the audit reads no clock
    )
