"""Telemetry on Zenoh: the fleet's state and events out, operator commands in.

Key expressions, under ``telemetry.prefix`` (default ``fleetctl/<fleet name>``):

    <prefix>/state              fleetctl.FleetState JSON, at ``state_rate_hz``
    <prefix>/events             every safety and lifecycle event, JSON
    <prefix>/cmd/stop           any payload (empty, binary, huge): every robot stops, the run ends
    <prefix>/cmd/resume/<id>    empty, or UTF-8 text up to MAX_COMMAND_BYTES: the operator
                                confirms a reconnected robot may move
    <prefix>/cmd/<anything else>  ignored, logged (rate-limited) and recorded as command_ignored

Commands go to the session's operator port (``fleetctl.operator.OperatorPort``), which
answers what it cannot take (an unknown robot, a robot not waiting) with a command_ignored
event; this module holds nothing of the loop or its gate. A stop never depends on its
payload: it is acted on before the payload is looked at, so nothing a sender puts there can
keep the robots moving. The session talks only to the configured endpoints (no multicast
scouting by default), so tests and dry runs stay on loopback; ``telemetry.zenoh_config``
names a Zenoh JSON5 file whose TLS, user/password authentication and access control apply
as Zenoh documents them (docs/distributed.md).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import structlog
import zenoh

from fleetctl.config import Telemetry
from fleetctl.operator import By, OperatorPort, OperatorStop
from fleetctl.reasons import Ending
from fleetctl.records import Event, RunInfo, TickRecord
from fleetctl.sinks.base import Sink
from fleetctl.sinks.schemas import fleet_state

log = structlog.get_logger(__name__)


def telemetry_state(record: TickRecord, info: RunInfo) -> dict:
    """The FleetState of a tick with what a live view shows beside it: the tick's lateness
    and each robot's pose age (s; null when never seen)."""
    msg = fleet_state(record, info)
    msg["lateness_s"] = float(record.lateness_s)
    for robot, age in zip(msg["robots"], np.asarray(record.pose_age_s, dtype=float).tolist()):
        robot["pose_age_s"] = age if math.isfinite(age) else None
    return msg

#: Largest payload read from a command other than a stop (a stop acts on any size), bytes.
MAX_COMMAND_BYTES = 4096
#: Characters of a stop's payload kept in its reason.
STOP_TEXT_CHARS = 200


def session_config(cfg: Telemetry) -> zenoh.Config:
    """A peer session on exactly the configured endpoints.

    With ``cfg.zenoh_config`` the file is the base (its TLS, authentication and access
    control stay as written); mode and scouting are always set from ``cfg``, and the
    endpoints when ``cfg`` lists any.
    """
    conf = zenoh.Config.from_file(cfg.zenoh_config) if cfg.zenoh_config else zenoh.Config()
    if not cfg.zenoh_config:
        conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.scouting))
    conf.insert_json5("scouting/gossip/enabled", json.dumps(cfg.scouting))
    if cfg.listen or not cfg.zenoh_config:
        conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    if cfg.connect or not cfg.zenoh_config:
        conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    return conf


def fleet_prefix(cfg: Telemetry, fleet_name: str) -> str:
    return cfg.prefix or f"fleetctl/{fleet_name}"


@dataclass(frozen=True)
class Command:
    """An operator command as understood: ``kind`` is stop, resume or ignored."""

    kind: str
    robot: str | None = None
    detail: str = ""


def _payload(sample) -> bytes:
    try:
        return sample.payload.to_bytes()
    except Exception:  # a payload that cannot even be read is still a payload
        return b""


def stop_reason(data: bytes) -> str:
    """What a stop's payload says, whatever it holds (never raises)."""
    if not data:
        return "no reason given"
    if len(data) > MAX_COMMAND_BYTES:
        return f"<{len(data)} bytes>"
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return f"<{len(data)} bytes, not UTF-8>"
    text = "".join(c if c.isprintable() else "?" for c in text)
    return text[:STOP_TEXT_CHARS] or "no reason given"


def parse_command(prefix: str, key: str, data: bytes) -> Command:
    """Classify a put on ``<prefix>/cmd/**`` by its form (never raises); whether the
    session can take it (a known robot, waiting) is the session's answer."""
    rest = key[len(prefix) + len("/cmd/"):] if key.startswith(prefix + "/cmd/") else None
    if rest == "stop":
        return Command("stop", detail=stop_reason(data))
    if rest is not None and rest.startswith("resume/"):
        robot = rest[len("resume/"):]
        if len(data) > MAX_COMMAND_BYTES:
            return Command("ignored", robot, f"resume of {robot[:64]!r} with a {len(data)}-byte payload "
                                             f"(limit {MAX_COMMAND_BYTES})")
        try:
            data.decode("utf-8")
        except UnicodeDecodeError:
            return Command("ignored", robot, f"resume of {robot[:64]!r} with a payload that is not UTF-8")
        return Command("resume", robot)
    shown = key[:120] + ("…" if len(key) > 120 else "")
    return Command("ignored", detail=f"unknown command {shown!r} ({len(data)} bytes)")


class CommandPlane:
    """Subscribes to ``<prefix>/cmd/**`` on ``session`` and hands each command to
    ``commands``, the session's operator port (:class:`~fleetctl.operator.OperatorPort`),
    on Zenoh's thread. A stop is handed over before anything else is done with the sample.
    """

    def __init__(self, session, prefix: str, commands: OperatorPort):
        self.prefix, self.commands = prefix, commands
        self._stop_key = f"{prefix}/cmd/stop"
        self._subs = [
            session.declare_subscriber(self._stop_key, self._stop),
            session.declare_subscriber(f"{prefix}/cmd/**", self._other),
        ]

    def _stop(self, sample) -> None:
        try:
            reason = stop_reason(_payload(sample))
        except Exception:  # nothing in the payload may prevent the stop
            reason = "payload not readable"
        self.commands.stop(OperatorStop(By.ZENOH, f"cmd/stop: {reason}"))

    def _other(self, sample) -> None:
        key = str(sample.key_expr)
        if key == self._stop_key:
            return  # handled by its own subscriber
        try:
            cmd = parse_command(self.prefix, key, _payload(sample))
            if cmd.kind == "resume":
                self.commands.resume(cmd.robot, By.ZENOH)
            else:
                self.commands.ignore(By.ZENOH, cmd.detail, cmd.robot)
        except Exception as exc:  # Zenoh's thread must survive anything a sender puts
            self.commands.ignore(By.ZENOH, f"command not understood ({type(exc).__name__})")

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []


class ZenohTelemetry(Sink):
    """Publishes the run on Zenoh; the operator's commands it hears go to ``commands``,
    the session's operator port (it holds nothing else of the session)."""

    def __init__(self, cfg: Telemetry, fleet_name: str, commands: OperatorPort):
        self.cfg = cfg
        self.prefix = fleet_prefix(cfg, fleet_name)
        self.commands = commands
        self.published = 0
        self._session = None
        self._plane: CommandPlane | None = None
        self._next_state_ns = 0
        self._info: RunInfo | None = None

    def on_start(self, info: RunInfo) -> None:
        self._info = info
        self._session = zenoh.open(session_config(self.cfg))
        self._state = self._session.declare_publisher(f"{self.prefix}/state")
        self._events = self._session.declare_publisher(f"{self.prefix}/events")
        self._plane = CommandPlane(self._session, self.prefix, self.commands)
        log.info("telemetry", prefix=self.prefix, listen=self.cfg.listen, connect=self.cfg.connect)

    def on_tick(self, record: TickRecord) -> None:
        if self._session is None or record.t_ns < self._next_state_ns:
            return
        self._next_state_ns = record.t_ns + int(1e9 / self.cfg.state_rate_hz)
        self._state.put(json.dumps(telemetry_state(record, self._info)))
        self.published += 1

    def on_event(self, event: Event) -> None:
        if self._session is not None:
            self._events.put(json.dumps(event.to_dict()))

    def on_stop(self, ending: Ending) -> None:
        if self._session is None:
            return
        self._plane.close()
        self._state.undeclare()
        self._events.undeclare()
        self._session.close()
        self._session = None
