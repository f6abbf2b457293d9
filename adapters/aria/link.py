"""AriaRobotLink: fleetctl's RobotLink for a real AmigoBot over the ARIA protocol.

Threads: the caller's (``send``/``stop``/``status``, none of which waits on the
link except ``stop``, which writes at once) and one I/O thread per link that reads
SIPs, writes setpoints at the command rate or on change within the byte budget,
re-sends them as keep-alive, stops a robot whose sends stopped (the command timeout),
declares the link lost when SIPs stop and reconnects with backoff.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import asdict
from typing import Any

import structlog
from fleetctl_adapters.aria.odometry import (
    OdometryTracker,
    compose,
    inverse,
    wheel_velocities,
)
from fleetctl_adapters.aria.packet import RESET_TYPES, Command, command
from fleetctl_adapters.aria.ratelimit import (
    ByteBudget,
    RateMeter,
    command_budget_bytes_per_s,
)
from fleetctl_adapters.aria.refusal import (
    V_TOLERANCE,
    W_TOLERANCE,
    CommandRefused,
    LinkCounters,
    summary,
)
from fleetctl_adapters.aria.session import (
    Cancelled,
    Session,
    close_session,
    open_session,
)
from fleetctl_adapters.aria.settings import AriaSettings
from fleetctl_adapters.aria.sip import Sip, is_sip, parse_sip
from fleetctl_adapters.aria.units import AMIGO_SH, RobotModel, rvel_deg_s, vel_mm_s

from fleetctl import AdapterContext, LinkError, RobotLinkBase, RobotStatus

log = structlog.get_logger(__name__)

#: Bytes of one full setpoint: a VEL and an RVEL frame (9 bytes each).
SETPOINT_BYTES = 18
_STOP_FRAMES = command(Command.VEL, 0) + command(Command.RVEL, 0)
#: Sonar readings assumed per SIP for the byte budget when the sonar is on (3 bytes each).
_SONAR_READINGS_PER_SIP = 3
def sip_bytes_per_s(model: RobotModel, sonar: bool, sip_period_s: float = 0.1) -> float:
    """Bytes/s of the robot's SIP stream."""
    per_sip = model.sip_frame_bytes + (3 * _SONAR_READINGS_PER_SIP if sonar else 0)
    return per_sip / sip_period_s



class AriaRobotLink(RobotLinkBase):
    """A RobotLink that drives an AmigoBot (``amigo`` or ``amigo-sh``) over ARIA.

    :param robot: has ``id``, ``link`` (a pyserial URL: ``/dev/ttyUSB0``,
        ``socket://host:8101``), ``v_max`` (m/s or None), ``w_max`` (rad/s or None).
    :param settings: an :class:`AriaSettings` or a mapping validated into one.
    :param context: the runtime's :class:`fleetctl.AdapterContext`.
    """

    Settings = AriaSettings
    #: What the link offers beyond the RobotLink protocol: ``estop()``.
    capabilities: frozenset[str] = frozenset({"estop"})

    def __init__(self, robot: Any, settings: AriaSettings | dict | None, context: AdapterContext | Any) -> None:
        super().__init__(str(robot.id))
        self.settings = settings if isinstance(settings, AriaSettings) else AriaSettings.model_validate(settings or {})
        self.url = str(robot.link)
        self._robot_limits = _robot_limits(robot, context)
        self._context = context
        self._log = log.bind(robot=self.robot_id)
        self.counters = LinkCounters()
        self._state_lock = threading.Lock()  # setpoint and status fields; never held across I/O
        self._cmd_lock = threading.Lock()  # read-setpoint-and-write is atomic against stop()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._session: Session | None = None
        self._setpoint = (0.0, 0.0)  # (v m/s, w rad/s) after limits
        self._sent: tuple[int, int] | None = None  # last (VEL mm/s, RVEL deg/s) written
        self._last_write = -math.inf
        self._next_write = -math.inf
        self._setpoint_rate = RateMeter(1.0)
        self._keepalive_s = self.settings.keepalive_s
        self._last_send = -math.inf  # monotonic s of the newest send()
        self._command_timeout_s = self.settings.command_timeout(getattr(getattr(context, "fleet", None), "rate_hz", None))
        self._warned: set[str] = set()
        self._rx_totals: dict[str, int] = {}
        self._reset_status()
        self._budget = self._make_budget(AMIGO_SH, 0.1)  # until the robot says what it is

    # -- RobotLinkBase hooks ------------------------------------------------------

    def _connect(self) -> None:
        if self._thread is not None:
            return
        session = open_session(self.url, self.robot_id, self.settings, self._robot_limits, self._closing)
        self._start_session(session, time.monotonic())
        self._thread = threading.Thread(target=self._run, name=f"aria-{self.robot_id}", daemon=True)
        self._thread.start()

    def _send(self, v: float, w: float) -> None:
        """Carry (v, w) as is, rounded to VEL's 1 mm/s and RVEL's 1 deg/s; refuse,
        and stop the robot, a command beyond its limits (:class:`CommandRefused`)."""
        v_max, w_max = self._limits()
        if not (abs(v) <= v_max + V_TOLERANCE and abs(w) <= w_max + W_TOLERANCE):  # NaN fails too
            self.counters.refused += 1
            self._log.warning("aria.command_refused", v=v, w=w, v_max=v_max, w_max=w_max)
            try:
                self._stop()
            except LinkError as exc:  # still refuse: the caller learns the link failed too
                raise CommandRefused(self.robot_id, v, w, v_max, w_max) from exc
            raise CommandRefused(self.robot_id, v, w, v_max, w_max)
        now = time.monotonic()
        with self._state_lock:
            changed = _wire((v, w)) != _wire(self._setpoint)
            self._setpoint = (v, w)
            self._last_send = now
        if changed:
            rate = self._setpoint_rate.mark(now)
            if rate > self.capacity_hz * 1.1 + 1:
                self._warn_saturated(requested_hz=rate)

    def _stop(self) -> None:
        self._write_now(_STOP_FRAMES, (0, 0))

    def estop(self) -> None:
        """Emergency stop (E_STOP): overrides the robot's deceleration. The setpoint
        becomes zero, so keep-alives after it command a standstill."""
        self._check_open()
        self._write_now(command(Command.E_STOP), None)

    def _status(self) -> RobotStatus:
        counters = self.link_counters()  # before the state lock, which it takes
        now = time.monotonic()
        with self._state_lock:
            age = now - self._last_sip_t if self._last_sip_t is not None else math.inf
            up = self._session is not None and not self.closed
            return RobotStatus(
                connected=up and not self._lost and age <= self.settings.sip_timeout_s,
                lost=self._lost,
                link_age_s=age,
                odometry=self._odometry,
                wheel_velocities=self._wheels,
                battery_v=self._battery_v,
                stalled=self._stalled,
                motors_enabled=self._motors_enabled,
                detail=f"{self._detail}; {summary(counters)}",
                counters=counters,
            )

    def _close(self) -> None:
        self._closing.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(self.settings.close_timeout_s)
            if thread.is_alive():
                self._log.warning("aria.io_thread_stuck", timeout_s=self.settings.close_timeout_s)
        with self._state_lock:
            session, self._session = self._session, None
            self._detail = "closed"
        if session is not None:
            close_session(session)
            self._retire(session)
        self._log.info("aria.closed", **self.link_counters())

    # -- public extras ------------------------------------------------------------

    @property
    def command_timeout_s(self) -> float:
        """s without a send after which the I/O thread stops the robot."""
        return self._command_timeout_s

    @property
    def capacity_hz(self) -> float:
        """Full setpoints (VEL + RVEL) per second the link's byte budget carries."""
        return self._budget.rate / SETPOINT_BYTES

    def link_counters(self) -> dict[str, int]:
        """Cumulative counts since construction, summed over every session.

        The link's own (:class:`LinkCounters`: ``sips``, ``refused``, ``write_errors``,
        ``reconnects``, ``lost``, ...), its receiver's (:class:`ReceiverStats`, with
        ``packets`` as ``frames``: ``bad_checksum``, ``resyncs``, ``junk_bytes``,
        ``false_headers``, ``rejected``, ``timeouts``, ...), and ``bytes_written``,
        ``bytes_read``. Cheap enough to call every tick; safe from any thread."""
        out = asdict(self.counters)
        with self._state_lock:
            totals = dict(self._rx_totals)
            session = self._session
        if session is not None:
            for k, v in self._session_totals(session).items():
                totals[k] = totals.get(k, 0) + v
        out.update(totals)
        return out

    @staticmethod
    def _session_totals(session: Session) -> dict[str, int]:
        stats = session.stream.receiver.stats
        out = {"frames" if k == "packets" else k: v for k, v in asdict(stats).items()}
        out["false_headers"] = stats.false_headers
        out["bytes_written"] = session.port.bytes_written
        out["bytes_read"] = session.port.bytes_read
        return out

    def _retire(self, session: Session) -> None:
        """Fold a finished session's receiver counters into the link's totals."""
        with self._state_lock:
            for k, v in self._session_totals(session).items():
                self._rx_totals[k] = self._rx_totals.get(k, 0) + v

    # -- the I/O thread -----------------------------------------------------------

    def _run(self) -> None:
        backoff = self.settings.reconnect_backoff_s
        next_attempt = 0.0
        while not self._closing.is_set():
            session = self._session
            if session is not None:
                try:
                    self._service(session)
                except LinkError as exc:
                    self._lose(session, exc)
                    next_attempt = time.monotonic() + backoff
                except Exception as exc:  # a bug must not leave a robot "connected" and unserviced
                    self._log.exception("aria.io_thread_error")
                    self._lose(session, LinkError(f"internal error: {exc!r}", self.robot_id))
                    next_attempt = time.monotonic() + backoff
            elif not self.settings.reconnect:
                self._closing.wait()
            elif not self._closing.wait(max(0.0, next_attempt - time.monotonic())):
                if self._reconnect():
                    backoff = self.settings.reconnect_backoff_s
                else:
                    backoff = min(2 * backoff, self.settings.reconnect_backoff_max_s)
                    next_attempt = time.monotonic() + backoff

    def _service(self, session: Session) -> None:
        for payload in session.stream.poll():
            self._handle(payload, time.monotonic())
        now = time.monotonic()
        with self._state_lock:
            last = self._last_sip_t
        if last is not None and now - last > self.settings.sip_timeout_s:
            raise LinkError(f"no SIP for {now - last:.2f} s", self.robot_id)
        self._expire(session, now)
        self._write_due(session, now)

    def _handle(self, payload: bytes, now: float) -> None:
        if is_sip(payload):
            try:
                sip = parse_sip(payload)
            except ValueError:
                self.counters.bad_sips += 1
                return
            self._take_sip(sip, now)
        elif payload[0] in RESET_TYPES:
            raise LinkError(f"robot reset (packet type 0x{payload[0]:02X})", self.robot_id)

    def _expire(self, session: Session, now: float) -> None:
        """Late means held: a moving setpoint whose send is older than the command timeout
        becomes zero, written at once (the keep-alives would otherwise drive it on)."""
        with self._cmd_lock:
            with self._state_lock:
                idle = now - self._last_send
                if idle <= self._command_timeout_s or _wire(self._setpoint) == (0, 0):
                    return
                self._setpoint = (0.0, 0.0)
            self.counters.command_timeouts += 1
            self._log.warning("aria.command_timeout", idle_s=round(idle, 3), timeout_s=self._command_timeout_s)
            self._force_write(session, _STOP_FRAMES, (0, 0), now)

    def _write_due(self, session: Session, now: float) -> None:
        """Write the setpoint if it changed (at most command_rate_hz) or a keep-alive is due."""
        with self._cmd_lock:
            with self._state_lock:
                want = _wire(self._setpoint)
            keepalive = now - self._last_write >= self._keepalive_s
            changed = want != self._sent and now >= self._next_write
            if not (keepalive or changed):
                return
            frames = self._frames_for(want, full=keepalive)
            if not self._budget.try_take(len(frames), now):
                self.counters.deferred_writes += 1
                return
            try:
                session.port.write(frames)
            except LinkError:
                self.counters.write_errors += 1
                raise
            self._sent, self._last_write = want, now
            self._next_write = now + 1.0 / self.settings.command_rate_hz
            if keepalive and not changed:
                self.counters.keepalives += 1
            else:
                self.counters.setpoints_written += 1

    def _frames_for(self, want: tuple[int, int], full: bool) -> bytes:
        """VEL and/or RVEL: only what changed, both for a keep-alive (either may have been lost)."""
        sent = self._sent
        out = b""
        if full or sent is None or sent[0] != want[0]:
            out += command(Command.VEL, want[0])
        if full or sent is None or sent[1] != want[1]:
            out += command(Command.RVEL, want[1])
        return out

    def _write_now(self, frames: bytes, sent: tuple[int, int] | None) -> None:
        """Zero the setpoint and write ``frames`` at once, ahead of the budget.

        Raises LinkError if a live link fails the write; during close() or while
        reconnecting it only logs (the robot's watchdog stops it within 2 s)."""
        with self._cmd_lock:
            with self._state_lock:
                self._setpoint = (0.0, 0.0)
                session = self._session
            if session is None:
                self._log.info("aria.stop_unsent", reason="not connected")
                return
            try:
                self._force_write(session, frames, sent, time.monotonic())
            except LinkError as exc:
                if self.closed:
                    self._log.warning("aria.stop_unsent", error=str(exc))
                    return
                raise

    def _force_write(self, session: Session, frames: bytes, sent: tuple[int, int] | None, now: float) -> None:
        """Write ``frames`` ahead of the budget (the caller holds the command lock)."""
        try:
            session.port.write(frames)
        except LinkError:
            self.counters.write_errors += 1
            raise
        self._budget.force_take(len(frames), now)
        self._sent, self._last_write = sent, now

    # -- sessions -----------------------------------------------------------------

    def _start_session(self, session: Session, now: float) -> None:
        self._budget = self._make_budget(session.model, session.sip_period_s)
        self._check_command_rate()
        self._keepalive_s = self._keepalive_for(session)
        tracker = OdometryTracker(session.model)
        first = tracker.update(session.first_sip)
        with self._state_lock:
            # After a reconnect the odometry continues from the last pose reported
            # (motion during the outage is not counted), whatever the robot's counters did.
            last = self._odometry
            self._odom_base = (0.0, 0.0, 0.0) if last is None else compose(last, inverse(first))
            self._tracker = tracker
            self._setpoint = (0.0, 0.0)
            self._sent, self._last_write, self._next_write = (0, 0), now, now
            self._lost = False
            self._session = session
            self._detail = f"{session.model.subclass} {session.identity.name!r} at {self.url}"
        self._take_sip(session.first_sip, now, pose=first)

    def _take_sip(self, sip: Sip, now: float, pose: tuple[float, float, float] | None = None) -> None:
        with self._state_lock:
            tracker = self._tracker
            model = tracker.model
            self._odometry = compose(self._odom_base, pose if pose is not None else tracker.update(sip))
            self._wheels = wheel_velocities(sip, model)
            self._battery_v = sip.battery_dv / 10.0
            self._stalled = sip.left_stalled or sip.right_stalled
            self._motors_enabled = sip.motors_enabled
            self._last_sip_t = now
        self.counters.sips += 1

    def _lose(self, session: Session, exc: LinkError) -> None:
        """The link failed: try to leave the robot stopped, release the port, report lost."""
        self.counters.lost += 1
        self._log.warning("aria.link_lost", error=str(exc))
        with self._state_lock:
            self._session = None
            self._lost = True
            self._setpoint = (0.0, 0.0)
            self._wheels, self._motors_enabled = None, False  # unknown now; odometry stays the last known
            self._detail = f"lost: {exc}; reconnecting" if self.settings.reconnect else f"lost: {exc}"
        try:
            # The robot may still hear us: stop it and CLOSE so the next session syncs cleanly.
            session.port.write(_STOP_FRAMES + CLOSE_ON_LOSS)
        except LinkError:
            pass  # the link is what failed; the robot's watchdog stops it within 2 s
        session.port.close()
        self._retire(session)

    def _reconnect(self) -> bool:
        try:
            session = open_session(self.url, self.robot_id, self.settings, self._robot_limits, self._closing)
        except Cancelled:
            return False
        except LinkError as exc:
            self._log.info("aria.reconnect_failed", error=str(exc))
            with self._state_lock:
                self._detail = f"lost: {exc}; reconnecting"
            return False
        if self._closing.is_set():
            close_session(session)
            return False
        self.counters.reconnects += 1
        self._start_session(session, time.monotonic())
        self._log.info("aria.reconnected", reconnects=self.counters.reconnects)
        return True

    # -- helpers ------------------------------------------------------------------

    def _reset_status(self) -> None:
        self._lost = False
        self._last_sip_t: float | None = None
        self._odometry: tuple[float, float, float] | None = None
        self._odom_base = (0.0, 0.0, 0.0)
        self._tracker: OdometryTracker | None = None
        self._wheels: tuple[float, float] | None = None
        self._battery_v: float | None = None
        self._stalled = False
        self._motors_enabled = False
        self._detail = "not connected"

    def _limits(self) -> tuple[float, float]:
        session = self._session
        if session is not None:
            return session.v_max, session.w_max
        v_cap, w_cap = self._robot_limits
        v = AMIGO_SH.abs_max_trans_mm_s / 1000.0
        w = math.radians(AMIGO_SH.abs_max_rot_deg_s)
        return min(v, v_cap or math.inf), min(w, w_cap or math.inf)

    def _keepalive_for(self, session: Session) -> float:
        """keepalive_s, tightened to a third of the watchdog the robot reports in its CONFIGpac."""
        watchdog_ms = session.config.watchdog_ms if session.config else None
        if watchdog_ms and watchdog_ms > 0 and self.settings.keepalive_s > watchdog_ms / 3000.0:
            self._log.info("aria.keepalive_tightened", watchdog_ms=watchdog_ms, keepalive_s=watchdog_ms / 3000.0)
            return watchdog_ms / 3000.0
        return self.settings.keepalive_s

    def _make_budget(self, model: RobotModel, sip_period_s: float) -> ByteBudget:
        sips = sip_bytes_per_s(model, self.settings.sonar, sip_period_s)
        rate = command_budget_bytes_per_s(self.settings.baud, self.settings.link_utilization, sips)
        return ByteBudget(rate, burst=2 * SETPOINT_BYTES, now=time.monotonic())

    def _check_command_rate(self) -> None:
        if self.settings.command_rate_hz > self.capacity_hz:
            self._warn_saturated(requested_hz=self.settings.command_rate_hz)

    def _warn_saturated(self, requested_hz: float) -> None:
        self._warn_once(
            "saturated",
            "aria.link_saturated",
            requested_hz=round(requested_hz, 1),
            capacity_hz=round(self.capacity_hz, 1),
            baud=self.settings.baud,
            detail=_SATURATED_ADVICE if requested_hz == self.settings.command_rate_hz else _FAST_LOOP_ADVICE,
        )

    def _warn_once(self, key: str, event: str, **kw: Any) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self._log.warning(event, **kw)


CLOSE_ON_LOSS = command(Command.CLOSE, 1)
_SATURATED_ADVICE = ("robot_link.settings.command_rate_hz is above what this baud rate carries: lower it to "
                     "the capacity (or raise baud where the robot allows)")
_FAST_LOOP_ADVICE = ("the loop changes setpoints faster than the link carries; the newest is written at "
                     "command_rate_hz and older ones are replaced, not queued: nothing to change unless the "
                     "robots lag (then lower rate_hz)")


def _wire(setpoint: tuple[float, float]) -> tuple[int, int]:
    """(VEL mm/s, RVEL deg/s) that carry ``setpoint``."""
    return vel_mm_s(setpoint[0]), rvel_deg_s(setpoint[1])


def _robot_limits(robot: Any, context: Any) -> tuple[float | None, float | None]:
    """(v_max m/s, w_max rad/s) of the robot, falling back on the fleet's limits when
    the context carries a fleet config (``fleet.limit(robot, name)``)."""
    limit = getattr(getattr(context, "fleet", None), "limit", None)
    if callable(limit):
        return limit(robot, "v_max"), limit(robot, "w_max")
    return getattr(robot, "v_max", None), getattr(robot, "w_max", None)
