"""Recompute a recording: feed its pose frames, clock times and link statuses through a
fresh control loop with the recorded config, and compare the commands, bit for bit.

    recompute(read_recording(path)).identical   # the law gives the recorded commands
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from fleetctl.sinks.reading import Recording, RecordingError
from fleetctl.errors import LinkError
from fleetctl.interfaces import ESTOP, PoseSourceBase, RobotLinkBase
from fleetctl.clock import SimClock
from fleetctl.session.loop import ControlLoop
from fleetctl.records import Event, TickRecord
from fleetctl.sinks.base import Sink
from fleetctl.types import EMPTY_FRAME, BodyPose, PoseFrame, RobotStatus


@dataclass
class Difference:
    """A command that the law does not reproduce: recorded vs recomputed (m/s, rad/s)."""

    tick: int
    t: float
    robot: str
    recorded: tuple[float, float]
    recomputed: tuple[float, float]


@dataclass
class Recompute:
    """The recorded pose frames fed through the control law again, compared with the
    recorded commands bit for bit. ``incomplete`` says why fewer ticks were compared."""

    ticks: int
    commands: int
    differing: int
    per_robot: dict[str, dict[str, Any]]
    first: list[Difference]
    event_differences: list[str]
    incomplete: str | None = None

    @property
    def identical(self) -> bool:
        return self.differing == 0 and not self.event_differences

    def to_dict(self) -> dict:
        out = asdict(self)
        out["identical"] = self.identical
        return out


class _StepClock(SimClock):
    """A simulated clock the replay sets to each recorded tick's start."""

    def set_ns(self, t_ns: int) -> None:
        self.advance(t_ns - self.now_ns())


class _RecordedSource(PoseSourceBase):
    """Hands the loop the frame recorded for the tick being replayed."""

    def __init__(self) -> None:
        super().__init__()
        self.frame: PoseFrame = EMPTY_FRAME

    def _latest(self) -> PoseFrame:
        return self.frame


class _RecordedLink(RobotLinkBase):
    capabilities = frozenset({ESTOP})

    """A robot link that reports the recorded status, fails where the recorded run's send
    failed, and keeps what the loop sent (v m/s, w rad/s)."""

    def __init__(self, robot_id: str, fail_ticks: set[int]) -> None:
        super().__init__(robot_id)
        self.state = RobotStatus(connected=True)
        self.tick = 0
        self.fail_ticks = fail_ticks
        self.sent: dict[int, tuple[float, float]] = {}
        self.estops: list[int] = []

    def _send(self, v: float, w: float) -> None:
        if self.tick in self.fail_ticks:
            raise LinkError("send failed in the recorded run", self.robot_id)
        self.sent[self.tick] = (v, w)

    def _stop(self) -> None:
        pass

    def estop(self) -> None:
        self.estops.append(self.tick)

    def _status(self) -> RobotStatus:
        return self.state


class _Capture(Sink):
    """Sink keeping the recomputed commands and the events of each tick."""

    def __init__(self) -> None:
        self.records: dict[int, TickRecord] = {}
        self.events: list[tuple[int, str, tuple[str, ...]]] = []
        self.tick = 0

    def on_tick(self, record: TickRecord) -> None:
        self.records[record.tick] = record
        self.tick = record.tick + 1

    def on_event(self, event: Event) -> None:
        self.events.append((self.tick, event.kind, tuple(event.robots)))


def recompute(rec: Recording, listed: int = 20) -> Recompute:
    """Feed the recorded frames, clock times and link statuses through a fresh
    :class:`~fleetctl.session.loop.ControlLoop` with the recorded config, from tick 0, and compare
    its commands (and the safety gate's events) with the recorded ones, exact float
    equality. ``listed``: differences kept in full. Failed sends come from ``/fleet/timing``
    and the operator's confirmations from their ``operator_resume`` events."""
    fleet, ids = rec.fleet, rec.ids
    ticks, incomplete = _replayable_ticks(rec)
    source, clock, capture = _RecordedSource(), _StepClock(), _Capture()
    fails = _failed_sends(rec, ids)
    links = {rid: _RecordedLink(rid, fails.get(rid, set())) for rid in ids}
    loop = ControlLoop(fleet, source, links, clock, [capture])
    if tuple(loop.ids) != ids:
        raise RecordingError(f"the recorded config orders robots {loop.ids}, the recording {ids}")
    statuses = _status_by_tick(rec, ids)
    confirmed = _operator_resumes(rec)
    loop.t0_ns = _start_ns(rec, ticks[0]) if ticks else 0
    try:
        for k in ticks:
            timing = rec.timing[k]
            source.frame = _frame(rec.frames[k])
            for rid, link in links.items():
                link.tick, link.state = k, statuses(k, rid)
            for rid in confirmed.get(k, ()):
                loop.safety.confirm_resume(rid)
            clock.set_ns(timing["now_ns"])
            loop.step(timing["t_ns"])
    finally:
        for link in links.values():
            link.close()
    return _compare(rec, ticks, capture, listed, incomplete)


def _start_ns(rec: Recording, first: int) -> int:
    """The recorded loop's t0 (clock ns), from its first tick: t_ns less t. A fixed-rate
    run's first tick is due at t0 (t = 0); a frame-paced run's, at its first frame's arrival.
    t was computed as an integer ns count times 1e-9, so rounding it back is exact."""
    return int(rec.timing[first]["t_ns"]) - round(float(rec.states[first]["t"]) * 1e9)


def _replayable_ticks(rec: Recording) -> tuple[list[int], str | None]:
    """Ticks 0, 1, … as long as state, timing and frame are all recorded (the law keeps
    state between ticks, so a gap ends the comparison)."""
    out: list[int] = []
    for k in rec.ticks:
        if k != len(out) or k not in rec.frames:
            why = "no pose frame" if k == len(out) else "missing (dropped by the recorder)"
            return out, f"stopped at tick {len(out)}: {why}; later ticks cannot be recomputed"
        out.append(k)
    return out, None


def _status_by_tick(rec: Recording, ids: tuple[str, ...]):
    """A function (tick, robot) → the RobotStatus the recorded run read at that tick: the
    newest status message at or before it (the recorder writes one whenever a field the
    safety gate reads changes)."""
    msgs = sorted(rec.status, key=lambda m: m["tick"])
    at = np.array([m["tick"] for m in msgs])
    parsed = [{s["id"]: _robot_status(s) for s in m["links"]} for m in msgs]
    default = RobotStatus(connected=True)

    def lookup(tick: int, rid: str) -> RobotStatus:
        i = int(np.searchsorted(at, tick, side="right")) - 1
        return parsed[i].get(rid, default) if i >= 0 else default

    return lookup


def _robot_status(s: dict) -> RobotStatus:
    odo, wheels = s.get("odometry"), s.get("wheel_velocities")
    return RobotStatus(
        connected=s["connected"],
        lost=s["lost"],
        link_age_s=math.inf if s["link_age_s"] is None else s["link_age_s"],
        odometry=None if odo is None else (odo["x"], odo["y"], odo["theta"]),
        wheel_velocities=None if wheels is None else (wheels["left"], wheels["right"]),
        battery_v=s["battery_v"],
        stalled=s["stalled"],
        motors_enabled=s["motors_enabled"],
        detail=s["detail"],
    )


def _failed_sends(rec: Recording, ids: tuple[str, ...]) -> dict[str, set[int]]:
    """Ticks whose send failed, per robot, as ``/fleet/timing`` recorded them."""
    out: dict[str, set[int]] = {}
    for k, timing in rec.timing.items():
        for rid in timing.get("send_failed", ()):
            out.setdefault(rid, set()).add(k)
    return out


def _operator_resumes(rec: Recording) -> dict[int, list[str]]:
    """tick → robots the operator confirmed before it: the gate records each confirmation
    as an ``operator_resume`` event at the first tick after it arrived."""
    out: dict[int, list[str]] = {}
    for e in rec.events:
        if e["kind"] == "operator_resume":
            out.setdefault(e["tick"], []).extend(e.get("robots", ()))
    return out


def _frame(msg: dict) -> PoseFrame:
    def num(x):
        return math.nan if x is None else x

    bodies = {b["name"]: BodyPose(num(b["x"]), num(b["y"]), num(b["theta"]), b["valid"]) for b in msg["bodies"]}
    return PoseFrame(bodies, msg["capture_ns"], msg["receive_ns"], msg["frame_number"], dict(msg["latency"]))


_LOOP_EVENTS_EXCLUDED = {"start", "stop", "preflight", "preflight_forced", "command_ignored"}  # not from a tick's inputs


def _compare(rec: Recording, ticks: list[int], capture: _Capture, listed: int, incomplete: str | None) -> Recompute:
    ids = rec.ids
    per_robot = {rid: {"differing_ticks": 0, "first_tick": None, "max_abs_dv": 0.0, "max_abs_dw": 0.0} for rid in ids}
    first: list[Difference] = []
    differing = 0
    for k in ticks:
        state, again = rec.states[k], capture.records[k]
        for i, (rid, r) in enumerate(zip(ids, state["robots"])):
            rv, rw, cv, cw = r["v"], r["w"], float(again.v[i]), float(again.w[i])
            if rv == cv and rw == cw:
                continue
            differing += 1
            stats = per_robot[rid]
            stats["differing_ticks"] += 1
            stats["first_tick"] = k if stats["first_tick"] is None else stats["first_tick"]
            stats["max_abs_dv"] = max(stats["max_abs_dv"], abs(cv - rv))
            stats["max_abs_dw"] = max(stats["max_abs_dw"], abs(cw - rw))
            if len(first) < listed:
                first.append(Difference(k, state["t"], rid, (rv, rw), (cv, cw)))
    last = ticks[-1] if ticks else -1
    recorded = sorted(
        (e["tick"], e["kind"], tuple(e.get("robots", ())))
        for e in rec.events
        if e["kind"] not in _LOOP_EVENTS_EXCLUDED and e.get("tick", -1) <= last
    )
    again = sorted(capture.events)
    event_diffs = [f"recorded only: tick {t} {k} {list(r)}" for t, k, r in sorted(set(recorded) - set(again))]
    event_diffs += [f"recomputed only: tick {t} {k} {list(r)}" for t, k, r in sorted(set(again) - set(recorded))]
    return Recompute(len(ticks), len(ticks) * len(ids), differing, per_robot, first, event_diffs, incomplete)
