"""The channels of a run, as a recording and the live view carry them, and what goes on each.

=========================  ============================  ===========================================
topic                      schema (encoding)             rate
=========================  ============================  ===========================================
``/fleet/state``           ``fleetctl.FleetState``       every tick (the recording contract)
                           (protobuf)
``/fleet/poses``           ``fleetctl.PoseFrame``        every tick: the frame the tick used, as the
                           (protobuf)                    pose source delivered it
``/fleet/timing``          ``fleetctl.LoopTiming``       every tick: deadline, start, lateness, compute
                           (protobuf)
``/fleet/metrics``         ``fleetctl.Metrics`` (JSON)   ``visual_hz``: each robot's error ‖z − target‖
                                                         and nearest neighbour, the smallest distance
``/fleet/status``          ``fleetctl.Status`` (JSON)    ``status_hz`` (10 Hz), and at once when a field
                                                         the safety gate reads changes
``/fleet/events``          ``fleetctl.Event`` (JSON)     every safety and lifecycle event
``/fleet/log``             ``foxglove.Log``              the same events, for Foxglove's Log panel
``/fleet/tf``              ``foxglove.FrameTransforms``  ``visual_hz`` (20 Hz): world → each robot
``/fleet/front_points``    ``foxglove.PosesInFrame``     ``visual_hz``: every robot's front point
``/fleet/scene``           ``foxglove.SceneUpdate``      ``visual_hz``: leaders' hull, targets, m(t)
``/fleet/scene/robots``    ``foxglove.SceneUpdate``      1 Hz and when a robot stops or resumes
``/fleet/scene/reference`` ``foxglove.SceneUpdate``      1 Hz: the planned path and the arena
=========================  ============================  ===========================================

A decimated channel takes a tick by its clock time, not its number
(:class:`~fleetctl.sinks.packed.Decimation`), so a varying tick rate keeps its rate.

Encoding cost decides the encodings (measured by benchmarks/bench_recorder.py). The
per-tick channels and the transforms, front points and scene are protobuf from templates
(:class:`~fleetctl.sinks.protobuf.Template`): each message is built once by the protobuf
runtime or the SDK's typed messages, and a batch of ticks (:class:`~fleetctl.sinks.packed.TickBatch`)
is encoded in one numpy scatter, no float formatted, every double carried exactly (NaN
included), so a replay reads back the very doubles the loop used. The rarer fleetctl
channels are JSON with JSON schemas (orjson; a number that is not finite is written
``null``); the robots, reference and log, rare, are the SDK's typed messages. Foxglove
decodes all of them with the schemas in the file and plots any field
(``/fleet/state.robots[:]{id=="R1"}.v``).
"""

from __future__ import annotations

from typing import Any

import foxglove
import numpy as np
from foxglove.messages import FrameTransforms, Log, PosesInFrame, SceneUpdate

from fleetctl.control.reference import trajectory_point
from fleetctl.records import RunInfo
from fleetctl.sinks import foxglove as fox
from fleetctl.sinks.messages import MetricsEncoder, PoseFrameEncoder, StateEncoder, TimingEncoder, status_message
from fleetctl.sinks.packed import Decimation, TickBatch
from fleetctl.sinks.protobuf import descriptor_set
from fleetctl.sinks.schemas import (
    EVENTS_TOPIC,
    FOXGLOVE_CHANNELS,
    FRONT_TOPIC,
    JSON_CHANNELS,
    LOG_TOPIC,
    METRICS_TOPIC,
    POSES_TOPIC,
    PROTOBUF_CHANNELS,
    REFERENCE_TOPIC,
    ROBOTS_TOPIC,
    SCENE_TOPIC,
    STATE_TOPIC,
    STATUS_TOPIC,
    TF_TOPIC,
    TIMING_TOPIC,
)
from fleetctl.sinks.schemas import dumps

#: The SDK's message type of each Foxglove schema: its schema goes in the file.
SDK_TYPES = {cls.get_schema().name: cls for cls in (FrameTransforms, Log, PosesInFrame, SceneUpdate)}


class FleetChannels:
    """Every channel of a run in one Foxglove context, and what a tick puts on each.

    The context carries each message to the sinks opened on it: the MCAP file, the
    WebSocket server, or both. ``only_subscribed`` skips building what no sink wants (a
    live view nobody watches, with no file, costs nothing).

    :param visual_hz: rate of the Foxglove scene, transform, front-point and metrics channels.
    """

    def __init__(self, context: foxglove.Context, info: RunInfo, *, visual_hz: float = 20.0,
                 only_subscribed: bool = False):
        self.info, self.only_subscribed = info, only_subscribed
        self.visual, self.reference = Decimation(visual_hz, info.period_s), Decimation(1.0, info.period_s)
        self.channels: dict[str, Any] = {}
        for topic, (_, schema) in JSON_CHANNELS.items():
            self.channels[topic] = foxglove.Channel(topic, schema=schema, context=context)
        protobuf = descriptor_set()
        for topic, name in PROTOBUF_CHANNELS.items():
            self.channels[topic] = foxglove.Channel(topic, message_encoding="protobuf", context=context,
                                                    schema=foxglove.Schema(name=name, encoding="protobuf", data=protobuf))
        for topic, name in FOXGLOVE_CHANNELS.items():
            self.channels[topic] = foxglove.Channel(topic, message_encoding="protobuf", context=context,
                                                    schema=SDK_TYPES[name].get_schema())
        fleet = info.fleet
        self.l = np.array([fleet.limit(fleet.robot(rid), "l") for rid in info.ids])
        self.reference_path, self.arena = _reference_path(fleet), fox.arena_outline(fleet)
        self.state, self.frame, self.timing = StateEncoder(info), PoseFrameEncoder(), TimingEncoder()
        self.metrics, self.view = MetricsEncoder(info), fox.ViewEncoder(info.ids, info.roles)
        self.written = self.seen_dropped = 0
        self.stopped: tuple | None = None  # the robots as last drawn
        self.robots_msg: Any = None
        self.reference_msg: Any = None
        self.t0_ns: int | None = None
        self.pending: list[tuple] = []  # events before the first tick's time is known

    def _wants(self, topic: str) -> bool:
        return not self.only_subscribed or self.channels[topic].has_sinks()

    def _log(self, topic: str, t_ns: int, message: Any) -> None:
        """One message: bytes, or an SDK message (encoded here)."""
        data = message if isinstance(message, bytes) else message.encode()
        self.channels[topic].log(data, log_time=max(0, int(t_ns)))
        self.written += 1

    def _log_each(self, topic: str, stamps: list[int], messages: Any) -> None:
        """One encoded message per tick, each at its tick's time (straight to the SDK's
        channel below its Python wrapper, which only checks the type: bytes)."""
        log = self.channels[topic].base.log
        for t_ns, message in zip(stamps, messages, strict=True):
            log(message, max(0, t_ns), None)
        self.written += len(stamps)

    def ticks(self, batch: TickBatch, visual: Any = True) -> None:
        """Log the messages of a batch of ticks, each channel's for all of them at once;
        ``visual`` False (one flag, or one per tick) skips the Foxglove view of a tick."""
        ints, visual = batch.ints, np.broadcast_to(visual, batch.k)
        if self.t0_ns is None:
            self.t0_ns = int(ints[0, 1])  # the loop's start: tick 0's deadline
            for event in self.pending:
                self._event(self.t0_ns, *event)
            self.pending.clear()
        stamps = ints[:, 1].tolist()
        if self._wants(STATE_TOPIC):
            self._log_each(STATE_TOPIC, stamps, self.state.many(batch))
        if batch.heads[0] is not None and self._wants(POSES_TOPIC):
            self._log_each(POSES_TOPIC, stamps, self.frame.many(batch))
        if self._wants(TIMING_TOPIC):
            self._log_each(TIMING_TOPIC, stamps, self.timing.many(batch))
        stopped, t_s, views = batch.column("stopped"), batch.column("t").tolist(), []
        for i, (tick, t, dropped) in enumerate(ints[:, [0, 1, 3]].tolist()):
            if visual[i] and self.visual.take(t):
                views.append(i)
            if batch.statuses[i] is not None and self._wants(STATUS_TOPIC):
                self._log(STATUS_TOPIC, t, dumps(status_message(t_s[i], tick, batch.statuses[i])))
            if visual[i]:
                self._scene_constants(t, stopped[i])
            self._note_drops(t, dropped)
        if views:
            self._visual(batch.select(views))

    def _visual(self, batch: TickBatch) -> None:
        """The Foxglove view and the metrics of a batch's decimated ticks."""
        stamps, pose, front = batch.ints[:, 1].tolist(), batch.column("pose"), batch.column("front")
        if self._wants(TF_TOPIC):
            self._log_each(TF_TOPIC, stamps, self.view.frame_transforms(stamps, pose))
        if self._wants(FRONT_TOPIC):
            self._log_each(FRONT_TOPIC, stamps, self.view.poses_in_frame(stamps, front, pose[..., 2]))
        if self._wants(SCENE_TOPIC):
            scenes = self.view.scene_updates(stamps, front, batch.column("target"), batch.column("ref_p"))
            self._log_each(SCENE_TOPIC, stamps, scenes)
        if self._wants(METRICS_TOPIC):
            self._log_each(METRICS_TOPIC, stamps, self.metrics.many(batch))

    def _scene_constants(self, t: int, stopped: np.ndarray) -> None:
        """The robots (frame-locked: redrawn when one stops or resumes) and the planned
        reference path, sent again every second so that a seek or a late viewer finds them."""
        info = self.info
        stopped = tuple(stopped.tolist())
        scheduled = self.reference.take(t)
        if stopped != self.stopped:
            self.stopped = stopped
            self.robots_msg = fox.robots_update(t, info.ids, info.roles, self.l, stopped)
            if self._wants(ROBOTS_TOPIC):
                self._log(ROBOTS_TOPIC, t, self.robots_msg)
        elif scheduled and self._wants(ROBOTS_TOPIC):
            self._log(ROBOTS_TOPIC, t, self.robots_msg)
        if scheduled and len(self.reference_path) and self._wants(REFERENCE_TOPIC):
            if self.reference_msg is None:
                self.reference_msg = fox.reference_update(t, self.reference_path, self.arena)
            self._log(REFERENCE_TOPIC, t, self.reference_msg)

    def _note_drops(self, t_ns: int, dropped: int) -> None:
        if dropped > self.seen_dropped and self._wants(LOG_TOPIC):
            text = f"recorder: queue full, {dropped - self.seen_dropped} record(s) dropped ({dropped} in all)"
            self._log(LOG_TOPIC, t_ns, fox.log(t_ns, "warning", text))
            self.seen_dropped = dropped

    def event(self, t_s: float, message: bytes, level: str, text: str) -> None:
        """An event (its ``fleetctl.Event`` JSON and its log line), at ``t_s`` after the first tick."""
        if self.t0_ns is None:
            self.pending.append((t_s, message, level, text))
        else:
            self._event(self.t0_ns, t_s, message, level, text)

    def flush_pending(self) -> None:
        """Log the events still waiting for a first tick (a run that never ticked)."""
        for event in self.pending:
            self._event(self.info.start_ns, *event)
        self.pending.clear()

    def _event(self, t0_ns: int, t_s: float, message: bytes, level: str, text: str) -> None:
        t_ns = t0_ns + round(t_s * 1e9)
        if self._wants(EVENTS_TOPIC):
            self._log(EVENTS_TOPIC, t_ns, message)
        if self._wants(LOG_TOPIC):
            self._log(LOG_TOPIC, t_ns, fox.log(t_ns, level, text))


def _reference_path(fleet: Any, step_s: float = 0.1, max_points: int = 2000) -> np.ndarray:
    """m(t) sampled over the run (its duration, else one lap, else 60 s), k×2 in m."""
    if fleet.trajectory is None:  # a law that tracks no trajectory
        return np.zeros((0, 2))
    horizon = fleet.duration_s or getattr(fleet.trajectory, "period", None) or 60.0
    ts = np.linspace(0.0, horizon, min(max_points, int(horizon / step_s) + 1))
    return np.array([trajectory_point(fleet.trajectory, float(t)).p for t in ts])

