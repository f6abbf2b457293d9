"""Replay pose source: the pose frames of a recording, delivered on the run's clock.

    fleetctl run --dry-run --poses-from logs/2026-12-12T10-31-02.mcap

reads the recording's ``/fleet/poses`` channel (the frames the recorded loop used, as its
pose source delivered them) and hands out, at each ``latest()``, the newest frame whose
recorded receive time, relative to the recording's first tick, has been reached by the
run's clock relative to this source's first ``latest()`` (the run's first tick). Capture
and receive times are shifted by the same offset, so pose ages are as recorded. With ``pacing: frames`` a tick
follows each recorded frame's receive time. The loop is open: the robots' motion does not change the poses. After the last frame the source
keeps returning it, so its poses go stale and the safety gate stops the robots.

A recording cut short (a killed run) is read up to its last complete chunk.
"""

from __future__ import annotations

import bisect
import math
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from fleetctl import (
    EMPTY_FRAME,
    AdapterContext,
    BodyPose,
    FleetError,
    PoseFrame,
    PoseSourceBase,
    PoseSourceError,
    read_recording,
)

__all__ = ["ReplayPoseSource"]

POSES_TOPIC = "/fleet/poses"  # the recording's channel of raw pose frames
TIMING_TOPIC = "/fleet/timing"  # each tick's deadline: the log time of its frame


class ReplaySettings(BaseModel):
    """``pose_source.settings`` of ``kind: replay``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    path: str = Field(description="The MCAP recording to take the poses from.")
    start_s: float = Field(0.0, ge=0.0, description="Skip this much of the recording, s.")


class ReplayPoseSource(PoseSourceBase):
    """Pose frames from a recording, on the run's clock (see the module docstring)."""

    Settings = ReplaySettings

    def __init__(self, settings: ReplaySettings | dict, context: AdapterContext):
        super().__init__()
        self.settings = settings if isinstance(settings, ReplaySettings) else ReplaySettings.model_validate(settings)
        self._clock = context.clock
        self._bodies = [r.body_key for r in context.fleet.robots]
        self._frames: list[PoseFrame] = []
        self._due_ns: list[int] = []  # each frame's receive time since the recording's start
        self._origin_ns: int | None = None  # the run's clock at the first latest()
        self._delivered = 0
        self._torn: str | None = None
        self._woken = False

    def _start(self) -> None:
        path = Path(self.settings.path)
        try:
            rec = read_recording(path, topics=(POSES_TOPIC, TIMING_TOPIC))
        except OSError as exc:
            raise PoseSourceError(f"replay: cannot read {path}: {exc}") from exc
        except FleetError as exc:
            raise PoseSourceError(f"replay: {path} is not an MCAP recording") from exc
        self._torn = rec.truncation if not rec.complete else None
        ticks = sorted(set(rec.frames) & set(rec.timing))
        if not ticks:
            raise PoseSourceError(f"replay: {path} holds no {POSES_TOPIC} frames")
        self._load(path, [(rec.timing[k]["t_ns"], rec.frames[k]) for k in ticks])

    def _load(self, path: Path, messages: list[tuple[int, dict]]) -> None:
        """``messages``: (its tick's deadline, frame) in tick order."""
        start_ns = messages[0][0] + round(self.settings.start_s * 1e9)  # the first tick's time
        missing = set(self._bodies) - {b["name"] for _, m in messages for b in m["bodies"]}
        if missing:
            raise PoseSourceError(f"replay: {path} has no poses for bodies {', '.join(sorted(missing))}")
        for _, msg in messages:
            due = msg["receive_ns"] - start_ns
            if self._due_ns and due < self._due_ns[-1]:
                continue  # a frame older than one already queued (the source repeated it)
            self._due_ns.append(due)
            self._frames.append(_frame(msg, -start_ns))
        first = max(0, bisect.bisect_right(self._due_ns, 0) - 1)  # start_s: the newest frame by then
        del self._due_ns[:first], self._frames[:first]

    def _origin(self) -> int:
        """The run's clock at this source's first use (the run's first tick)."""
        if self._origin_ns is None:
            self._origin_ns = self._clock.now_ns()
        return self._origin_ns

    def _latest(self) -> PoseFrame:
        origin = self._origin()
        k = bisect.bisect_right(self._due_ns, self._clock.now_ns() - origin) - 1
        if k < 0:
            return EMPTY_FRAME
        self._delivered = max(self._delivered, k + 1)
        return _shifted(self._frames[k], origin)

    def wait_frame(self, deadline_ns: int) -> bool:
        """``pacing: frames``: wait for the next recorded frame's receive time (True), or
        until ``deadline_ns`` (False; always, after the last frame)."""
        self._check_open()
        origin = self._origin()
        k = self._delivered  # the first frame not yet handed out
        if k < len(self._due_ns) and not self._woken and origin + self._due_ns[k] <= deadline_ns:
            self._clock.sleep_until(origin + self._due_ns[k])
            return True
        self._clock.sleep_until(deadline_ns)
        return False

    def wake(self) -> None:
        self._woken = True
        self._clock.interrupt()

    def status(self) -> dict:
        return {
            "frames": self._delivered,
            "total": len(self._frames),
            "exhausted": bool(self._frames) and self._delivered == len(self._frames),
            "torn": self._torn or "",
        }


def _frame(msg: dict, shift_ns: int) -> PoseFrame:
    """A recorded frame with its times moved by ``shift_ns`` (to the recording's start);
    a null coordinate or latency (not finite when recorded) is NaN."""

    def num(x):
        return math.nan if x is None else x

    bodies = {b["name"]: BodyPose(num(b["x"]), num(b["y"]), num(b["theta"]), b["valid"]) for b in msg["bodies"]}
    return PoseFrame(
        bodies, msg["capture_ns"] + shift_ns, msg["receive_ns"] + shift_ns, msg["frame_number"],
        {k: num(v) for k, v in msg["latency"].items()},
    )


def _shifted(frame: PoseFrame, offset_ns: int) -> PoseFrame:
    return PoseFrame(frame.bodies, frame.capture_ns + offset_ns, frame.receive_ns + offset_ns,
                     frame.frame_number, frame.latency)
