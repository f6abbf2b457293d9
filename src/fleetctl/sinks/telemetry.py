"""Telemetry on Zenoh: the fleet's state and events out, operator commands in.

Key expressions, under ``telemetry.prefix`` (default ``fleetctl/<fleet name>``):

    <prefix>/state              fleetctl.FleetState JSON, at ``state_rate_hz``
    <prefix>/events             every safety and lifecycle event, JSON
    <prefix>/cmd/stop           put anything: every robot stops and the run ends
    <prefix>/cmd/resume/<id>    the operator confirms a reconnected robot may move

The session talks only to the configured endpoints (no multicast scouting by default),
so tests and dry runs stay on loopback.
"""

from __future__ import annotations

import json

import structlog
import zenoh

from fleetctl.config import Telemetry
from fleetctl.reasons import End, Ending
from fleetctl.sinks.base import Event, RunInfo, Sink, TickRecord
from fleetctl.sinks.state import fleet_state

log = structlog.get_logger(__name__)


def session_config(cfg: Telemetry) -> zenoh.Config:
    """A peer session on exactly the configured endpoints."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.scouting))
    conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    return conf


class ZenohTelemetry(Sink):
    """Publishes the run on Zenoh; ``loop`` (a ControlLoop) receives the operator's commands."""

    def __init__(self, cfg: Telemetry, fleet_name: str, loop):
        self.cfg = cfg
        self.prefix = cfg.prefix or f"fleetctl/{fleet_name}"
        self.loop = loop
        self.published = 0
        self._session = None
        self._subscribers: list = []
        self._next_state_ns = 0
        self._info: RunInfo | None = None

    def on_start(self, info: RunInfo) -> None:
        self._info = info
        self._session = zenoh.open(session_config(self.cfg))
        self._state = self._session.declare_publisher(f"{self.prefix}/state")
        self._events = self._session.declare_publisher(f"{self.prefix}/events")
        self._subscribers = [
            self._session.declare_subscriber(f"{self.prefix}/cmd/stop", self._on_stop_command),
            self._session.declare_subscriber(f"{self.prefix}/cmd/resume/*", self._on_resume_command),
        ]
        log.info("telemetry", prefix=self.prefix, listen=self.cfg.listen, connect=self.cfg.connect)

    def on_tick(self, record: TickRecord) -> None:
        if self._session is None or record.t_ns < self._next_state_ns:
            return
        self._next_state_ns = record.t_ns + int(1e9 / self.cfg.state_rate_hz)
        self._state.put(json.dumps(fleet_state(record, self._info)))
        self.published += 1

    def on_event(self, event: Event) -> None:
        if self._session is not None:
            self._events.put(json.dumps(event.to_dict()))

    def on_stop(self, ending: Ending) -> None:
        if self._session is None:
            return
        for sub in self._subscribers:
            sub.undeclare()
        self._state.undeclare()
        self._events.undeclare()
        self._session.close()
        self._session = None

    # Zenoh calls these on its own threads; the loop acts on them at its next tick.
    def _on_stop_command(self, sample) -> None:
        text = sample.payload.to_string() or "no reason given"
        self.loop.request_stop(Ending(End.OPERATOR, f"zenoh cmd/stop: {text}"))

    def _on_resume_command(self, sample) -> None:
        robot_id = str(sample.key_expr).rsplit("/", 1)[-1]
        if robot_id in self.loop.ids:
            self.loop.safety.confirm_resume(robot_id)
            log.info("operator confirmed resume", robot=robot_id)
