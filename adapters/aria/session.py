"""One connection to one robot: open the port, SYNC0/1/2, OPEN, configure, ENABLE.

The handshake follows ARIA's client (aria-protocol.md §2): each SYNC step waits
for its echo; a wrong echo restarts at SYNC0; SIPs instead of an echo mean the
robot is still OPEN from an earlier client, so it is sent CLOSE until it falls
silent, and the sync starts over. Every wait is bounded by the attempt's deadline.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import structlog
from fleetctl_adapters.aria.packet import (
    SIP_TYPES,
    Command,
    PacketType,
    command,
    plausible_server_frame,
)
from fleetctl_adapters.aria.receiver import PacketReceiver
from fleetctl_adapters.aria.settings import AriaSettings
from fleetctl_adapters.aria.sip import (
    Identity,
    RobotConfig,
    Sip,
    is_sip,
    parse_config,
    parse_sip,
    parse_sync2,
)
from fleetctl_adapters.aria.transport import Port
from fleetctl_adapters.aria.units import AMIGO_SH, MODELS, RobotModel, model_for_subclass

from fleetctl import LinkError, LinkTimeout

log = structlog.get_logger(__name__)

SYNC_FRAMES = (command(Command.SYNC0), command(Command.SYNC1), command(Command.SYNC2))
#: OPEN and CLOSE as ARIA sends them (int 1); bare forms are accepted by robots too.
OPEN_FRAME = command(Command.OPEN, 1)
CLOSE_FRAME = command(Command.CLOSE, 1)
#: Rates ARIA blasts CLOSE at when a serial robot stays silent (it may sit at a switched rate).
BLAST_BAUDS = (9600, 38400, 115200, 19200, 57600)
#: How long CLOSE is repeated at a robot that is still OPEN (ARIA: ~200 ms).
CLOSE_OPEN_ROBOT_S = 0.2
#: After ENABLE, how long to wait for a SIP showing the motors on before going ahead.
ENABLE_WAIT_S = 0.5


class Cancelled(LinkError):
    """close() was called while a connection attempt was running."""


class PacketStream:
    """Frames from a port, one at a time, with bounded waits."""

    def __init__(self, port: Port, cancel: threading.Event) -> None:
        self.port = port
        # Robot-to-client traffic only: a frame of impossible type or length is a false header.
        self.receiver = PacketReceiver(check=plausible_server_frame)
        self._queue: deque[bytes] = deque()
        self._cancel = cancel

    def poll(self) -> list[bytes]:
        """One read (at most the port's read timeout); the frames it completed."""
        out = list(self._queue) + self.receiver.feed(self.port.read_some(), time.monotonic())
        self._queue.clear()
        return out

    def next(self, timeout_s: float) -> bytes | None:
        """The next frame's payload, or None after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not self._queue:
            if self._cancel.is_set():
                raise Cancelled("closed while connecting", self.port.robot_id)
            if time.monotonic() >= deadline:
                return None
            self._queue.extend(self.receiver.feed(self.port.read_some(), time.monotonic()))
        return self._queue.popleft()

    def flush(self) -> None:
        self.port.flush_input()
        self.receiver.reset()
        self._queue.clear()


@dataclass
class Session:
    """An open, enabled connection and what the robot told us about itself.

    v_max: m/s, w_max: rad/s: the limits beyond which the link refuses a command.
    sip_period_s: the robot's SIP cycle, s.
    """

    port: Port
    stream: PacketStream
    identity: Identity
    model: RobotModel
    config: RobotConfig | None
    v_max: float
    w_max: float
    sip_period_s: float
    first_sip: Sip


def open_session(
    url: str,
    robot_id: str,
    settings: AriaSettings,
    robot_limits: tuple[float | None, float | None],
    cancel: threading.Event,
) -> Session:
    """Connect to the robot at ``url``; raises LinkError/LinkTimeout, leaving nothing open."""
    deadline = time.monotonic() + settings.connect_timeout_s
    port = Port(url, settings.baud, robot_id, settings.write_timeout_s)
    try:
        stream = PacketStream(port, cancel)
        identity = sync(stream, settings, deadline)
        model = _choose_model(identity, settings, robot_id)
        port.write(OPEN_FRAME)
        config = _request_config(stream, settings, deadline)
        v_max, w_max = _limits(model, config, robot_limits)
        _configure(port, settings, v_max, w_max)
        first = _wait_enabled(stream, settings, deadline, robot_id)
    except BaseException:
        port.close()
        raise
    sip_period = config.sip_cycle_ms / 1000.0 if config and config.sip_cycle_ms else 0.1
    log.info(
        "aria.connected", robot=robot_id, url=url, name=identity.name, subclass=identity.subclass,
        model=model.subclass, v_max=v_max, w_max=w_max, config=config is not None,
    )
    return Session(port, stream, identity, model, config, v_max, w_max, sip_period, first)


def sync(stream: PacketStream, settings: AriaSettings, deadline: float) -> Identity:
    """SYNC0, SYNC1, SYNC2 with echo checks; returns the SYNC2 strings."""
    port = stream.port
    stream.flush()
    step = silent = 0
    for _ in range(settings.sync_attempts):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        port.write(SYNC_FRAMES[step])
        reply = stream.next(min(settings.sync_timeout_s, remaining))
        if reply is None:
            silent += 1
            step = 0
            _nudge_silent_robot(stream, settings, silent)
        elif reply[0] == step and step < 2:
            step += 1
        elif reply[0] == step:
            try:
                return parse_sync2(reply)
            except ValueError as exc:
                log.warning("aria.bad_sync2", robot=port.robot_id, error=str(exc))
                step = 0
        elif reply[0] in SIP_TYPES:
            _close_open_robot(stream)
            step = 0
        else:
            # A stale or out-of-step reply (0xFF: robot reset): drain and start over.
            stream.flush()
            step = 0
    raise LinkTimeout(f"no SYNC handshake with {port.url} (silent replies: {silent})", port.robot_id)


def _close_open_robot(stream: PacketStream) -> None:
    """The robot is still OPEN (an earlier client): CLOSE it while SIPs keep coming."""
    port = stream.port
    log.info("aria.closing_open_robot", robot=port.robot_id, url=port.url)
    end = time.monotonic() + CLOSE_OPEN_ROBOT_S
    port.write(CLOSE_FRAME)
    while (left := end - time.monotonic()) > 0:
        if stream.next(left) is not None:
            port.write(CLOSE_FRAME)
    stream.flush()


def _nudge_silent_robot(stream: PacketStream, settings: AriaSettings, silent: int) -> None:
    """ARIA's remedies for silence: CLOSE at every rate (robot left at a switched
    baud; a no-op on sockets), later OPEN (robot synced but never opened)."""
    port = stream.port
    if silent == 2:
        for baud in BLAST_BAUDS:
            port.baud = baud
            port.write(CLOSE_FRAME)
            port.drain()
        port.baud = settings.baud
        stream.flush()
    elif silent == 4:
        port.write(OPEN_FRAME)


def _choose_model(identity: Identity, settings: AriaSettings, robot_id: str) -> RobotModel:
    reported = model_for_subclass(identity.subclass)
    if settings.model != "auto":
        chosen = MODELS[settings.model]
        if reported is not chosen:
            log.warning(
                "aria.model_override", robot=robot_id, reported=identity.subclass, using=chosen.subclass
            )
        return chosen
    if reported is None:
        raise LinkError(
            f"robot {identity.name!r} reports class {identity.robot_class!r} subclass "
            f"{identity.subclass!r}, not an AmigoBot; set settings.model to 'amigo' or "
            "'amigo-sh' to drive it with those unit factors",
            robot_id,
        )
    return reported


def _request_config(stream: PacketStream, settings: AriaSettings, deadline: float) -> RobotConfig | None:
    """Ask for the CONFIGpac (re-asking, as ARIA does); None if it does not come in time."""
    if settings.config_timeout_s <= 0:
        return None
    end = min(deadline, time.monotonic() + settings.config_timeout_s)
    while (left := end - time.monotonic()) > 0:
        stream.port.write(command(Command.CONFIG, 1))
        ask_end = time.monotonic() + min(left, 0.3)
        while (wait := ask_end - time.monotonic()) > 0:
            reply = stream.next(wait)
            if reply and reply[0] == PacketType.CONFIG:
                try:
                    return parse_config(reply)
                except ValueError as exc:
                    log.warning("aria.bad_config", robot=stream.port.robot_id, error=str(exc))
    log.info("aria.no_config", robot=stream.port.robot_id, detail="using ARIA's default limits")
    return None


def _limits(
    model: RobotModel, config: RobotConfig | None, robot_limits: tuple[float | None, float | None]
) -> tuple[float, float]:
    """(v_max m/s, w_max rad/s): the robot's TOP values (or ARIA's ceilings), capped by the fleet file."""
    v_top = model.abs_max_trans_mm_s / 1000.0
    w_top = math.radians(model.abs_max_rot_deg_s)
    if config is not None and config.trans_vel_top_mm_s > 0:
        v_top = config.trans_vel_top_mm_s / 1000.0
    if config is not None and config.rot_vel_top_deg_s > 0:
        w_top = math.radians(config.rot_vel_top_deg_s)
    v_cap, w_cap = robot_limits
    return min(v_top, v_cap if v_cap else math.inf), min(w_top, w_cap if w_cap else math.inf)


def _configure(port: Port, settings: AriaSettings, v_max: float, w_max: float) -> None:
    """Everything the robot forgets at CLOSE, then ENABLE and a zero setpoint."""
    frames = [command(Command.SONAR, int(settings.sonar))]
    if settings.reset_odometry:
        frames.append(command(Command.SETO))
    frames += [command(Command.SETV, v_max * 1000.0), command(Command.SETRV, math.degrees(w_max))]
    for cmd, value, sign in (
        (Command.SETA, settings.trans_accel, 1000.0),
        (Command.SETA, settings.trans_decel, -1000.0),
        (Command.SETRA, settings.rot_accel, math.degrees(1.0)),
        (Command.SETRA, settings.rot_decel, -math.degrees(1.0)),
    ):
        if value is not None:
            frames.append(command(cmd, value * sign))
    frames += [command(Command.ENABLE, 1), command(Command.VEL, 0), command(Command.RVEL, 0)]
    for f in frames:
        port.write(f)


def _wait_enabled(stream: PacketStream, settings: AriaSettings, deadline: float, robot_id: str) -> Sip:
    """The first SIP that shows the motors on (so it follows SETO); after ENABLE_WAIT_S
    any SIP will do, with a warning. Raises LinkTimeout if no SIP comes at all."""
    soft_end = time.monotonic() + ENABLE_WAIT_S
    hard_end = min(deadline, time.monotonic() + max(settings.sip_timeout_s, ENABLE_WAIT_S))
    latest: Sip | None = None
    while (left := hard_end - time.monotonic()) > 0:
        reply = stream.next(left)
        if reply is None or not is_sip(reply):
            continue
        try:
            latest = parse_sip(reply)
        except ValueError:
            continue
        if latest.motors_enabled:
            return latest
        if time.monotonic() >= soft_end:
            break
    if latest is None:
        raise LinkTimeout("robot sends no SIPs after OPEN", robot_id)
    log.warning("aria.motors_not_enabled", robot=robot_id, detail="check the robot's motor switch")
    return latest


def close_session(session: Session) -> None:
    """ENABLE 0 then CLOSE, best effort, then release the port; never raises."""
    try:
        session.port.write(command(Command.ENABLE, 0) + CLOSE_FRAME)
    except LinkError as exc:
        log.info("aria.close_unsent", robot=session.port.robot_id, error=str(exc))
    session.port.close()


def session_totals(session: Session) -> dict[str, int]:
    """A session's receiver counters (``packets`` as ``frames``) and its port's byte counts."""
    stats = session.stream.receiver.stats
    # its fields are ints: read as they are (asdict deep-copies them, tens of µs a tick per link)
    out = {"frames" if k == "packets" else k: v for k, v in vars(stats).items()}
    out["false_headers"] = stats.false_headers
    out["bytes_written"] = session.port.bytes_written
    out["bytes_read"] = session.port.bytes_read
    return out


def keepalive_for(session: Session, settings: AriaSettings) -> float:
    """keepalive_s, tightened to a third of the watchdog the robot reports in its CONFIGpac."""
    watchdog_ms = session.config.watchdog_ms if session.config else None
    if watchdog_ms and watchdog_ms > 0 and settings.keepalive_s > watchdog_ms / 3000.0:
        log.info("aria.keepalive_tightened", robot=session.port.robot_id, watchdog_ms=watchdog_ms,
                 keepalive_s=watchdog_ms / 3000.0)
        return watchdog_ms / 3000.0
    return settings.keepalive_s


def robot_limits(robot: Any, context: Any) -> tuple[float | None, float | None]:
    """(v_max m/s, w_max rad/s) of the robot, falling back on the fleet's limits when
    the context carries a fleet config (``fleet.limit(robot, name)``)."""
    limit = getattr(getattr(context, "fleet", None), "limit", None)
    if callable(limit):
        return limit(robot, "v_max"), limit(robot, "w_max")
    return getattr(robot, "v_max", None), getattr(robot, "w_max", None)


def link_limits(session: Session | None, robot_limits: tuple[float | None, float | None]) -> tuple[float, float]:
    """(v_max m/s, w_max rad/s) the link carries: the session's, or before one the robot's
    capped by ARIA's ceilings."""
    if session is not None:
        return session.v_max, session.w_max
    v_cap, w_cap = robot_limits
    v = AMIGO_SH.abs_max_trans_mm_s / 1000.0
    w = math.radians(AMIGO_SH.abs_max_rot_deg_s)
    return min(v, v_cap or math.inf), min(w, w_cap or math.inf)
