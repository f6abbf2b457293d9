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
from fleetctl.sinks import schemas
from fleetctl.sinks.messages import MetricsEncoder, PoseFrameEncoder, StateEncoder, TimingEncoder, status_message
from fleetctl.sinks.packed import Decimation, TickBatch
from fleetctl.sinks.protobuf import descriptor_set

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
        protobuf = descriptor_set()
        by_topic = {topic: schema for topic, (_, schema) in schemas.JSON_CHANNELS.items()}
        by_topic |= {topic: foxglove.Schema(name=name, encoding="protobuf", data=protobuf)
                     for topic, name in schemas.PROTOBUF_CHANNELS.items()}
        by_topic |= {topic: SDK_TYPES[name].get_schema() for topic, name in schemas.FOXGLOVE_CHANNELS.items()}
        self.channels = {topic: foxglove.Channel(topic, schema=schema, context=context, message_encoding=None
                                                 if topic in schemas.JSON_CHANNELS else "protobuf")
                         for topic, schema in by_topic.items()}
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
        """One message, if a sink wants it: bytes, or an SDK message (encoded here)."""
        if self._wants(topic):
            data = message if isinstance(message, bytes) else message.encode()
            self.channels[topic].log(data, log_time=max(0, int(t_ns)))
            self.written += 1

    def _log_each(self, topic: str, stamps: list[int], encode: Any, *args: Any) -> None:
        """If a sink wants them, the messages ``encode(*args)`` gives, one per tick at its
        tick's time (straight to the SDK's channel below its Python wrapper, which only
        checks the type: bytes)."""
        if not self._wants(topic):
            return
        log = self.channels[topic].base.log
        for t_ns, message in zip(stamps, encode(*args), strict=True):
            log(message, max(0, t_ns), None)
        self.written += len(stamps)

    def ticks(self, batch: TickBatch, visual: Any = True) -> None:
        """Log the messages of a batch of ticks, each channel's for all of them at once;
        ``visual`` False (one flag, or one per tick) skips the Foxglove view of a tick."""
        ints, visual = batch.ints, np.broadcast_to(visual, batch.k)
        if self.t0_ns is None:
            self.t0_ns = int(ints[0, 1])  # the loop's start: tick 0's deadline
            self.flush_pending(self.t0_ns)
        stamps = ints[:, 1].tolist()
        self._log_each(schemas.STATE_TOPIC, stamps, self.state.many, batch)
        if batch.heads[0] is not None:
            self._log_each(schemas.POSES_TOPIC, stamps, self.frame.many, batch)
        self._log_each(schemas.TIMING_TOPIC, stamps, self.timing.many, batch)
        stopped, t_s, views = batch.column("stopped"), batch.column("t").tolist(), []
        for i, (tick, t, dropped) in enumerate(ints[:, [0, 1, 3]].tolist()):
            if visual[i] and self.visual.take(t):
                views.append(i)
            if batch.statuses[i] is not None and self._wants(schemas.STATUS_TOPIC):
                self._log(schemas.STATUS_TOPIC, t, schemas.dumps(status_message(t_s[i], tick, batch.statuses[i])))
            if visual[i]:
                self._scene_constants(t, stopped[i])
            self._note_drops(t, dropped)
        if views:
            self._visual(batch.select(views))

    def _visual(self, batch: TickBatch) -> None:
        """The Foxglove view and the metrics of a batch's decimated ticks."""
        stamps, pose, front = batch.ints[:, 1].tolist(), batch.column("pose"), batch.column("front")
        self._log_each(schemas.TF_TOPIC, stamps, self.view.frame_transforms, stamps, pose)
        self._log_each(schemas.FRONT_TOPIC, stamps, self.view.poses_in_frame, stamps, front, pose[..., 2])
        self._log_each(schemas.SCENE_TOPIC, stamps, self.view.scene_updates, stamps, front, batch.column("target"),
                       batch.column("ref_p"))
        self._log_each(schemas.METRICS_TOPIC, stamps, self.metrics.many, batch)

    def _scene_constants(self, t: int, stopped: np.ndarray) -> None:
        """The robots (frame-locked: redrawn when one stops or resumes) and the planned
        reference path, sent again every second so that a seek or a late viewer finds them."""
        stopped, scheduled = tuple(stopped.tolist()), self.reference.take(t)
        if stopped != self.stopped:
            self.stopped = stopped
            self.robots_msg = fox.robots_update(t, self.info.ids, self.info.roles, self.l, stopped)
        elif not scheduled:
            return
        self._log(schemas.ROBOTS_TOPIC, t, self.robots_msg)
        if scheduled and len(self.reference_path) and self._wants(schemas.REFERENCE_TOPIC):
            if self.reference_msg is None:
                self.reference_msg = fox.reference_update(t, self.reference_path, self.arena)
            self._log(schemas.REFERENCE_TOPIC, t, self.reference_msg)

    def _note_drops(self, t_ns: int, dropped: int) -> None:
        if dropped > self.seen_dropped and self._wants(schemas.LOG_TOPIC):
            text = f"recorder: queue full, {dropped - self.seen_dropped} record(s) dropped ({dropped} in all)"
            self._log(schemas.LOG_TOPIC, t_ns, fox.log(t_ns, "warning", text))
            self.seen_dropped = dropped

    def event(self, t_s: float, message: bytes, level: str, text: str) -> None:
        """An event (its ``fleetctl.Event`` JSON and its log line), at ``t_s`` after the first tick."""
        self.pending.append((t_s, message, level, text))
        if self.t0_ns is not None:
            self.flush_pending(self.t0_ns)

    def flush_pending(self, t0_ns: int | None = None) -> None:
        """Log the events waiting for the first tick's time ``t0_ns`` (None, a run that
        never ticked: its start)."""
        t0_ns = self.info.start_ns if t0_ns is None else t0_ns
        for t_s, message, level, text in self.pending:
            t_ns = t0_ns + round(t_s * 1e9)
            self._log(schemas.EVENTS_TOPIC, t_ns, message)
            if self._wants(schemas.LOG_TOPIC):
                self._log(schemas.LOG_TOPIC, t_ns, fox.log(t_ns, level, text))
        self.pending.clear()


def _reference_path(fleet: Any, step_s: float = 0.1, max_points: int = 2000) -> np.ndarray:
    """m(t) sampled over the run (its duration, else one lap, else 60 s), k×2 in m."""
    if fleet.trajectory is None:  # a law that tracks no trajectory
        return np.zeros((0, 2))
    horizon = fleet.duration_s or getattr(fleet.trajectory, "period", None) or 60.0
    ts = np.linspace(0.0, horizon, min(max_points, int(horizon / step_s) + 1))
    return np.array([trajectory_point(fleet.trajectory, float(t)).p for t in ts])
