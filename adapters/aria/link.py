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
from typing import Any

import structlog
from fleetctl_adapters.aria.model import DYNAMICS, Dynamics
from fleetctl_adapters.aria.odometry import OdometryTracker
from fleetctl_adapters.aria.packet import RESET_TYPES, Command, command
from fleetctl_adapters.aria.ratelimit import (
    SETPOINT_BYTES,
    ByteBudget,
    RateMeter,
    SaturationWarning,
    setpoint_budget,
    sip_bytes_per_s,
)
from fleetctl_adapters.aria.refusal import (
    V_TOLERANCE,
    W_TOLERANCE,
    CommandRefused,
    LinkCounters,
    summary,
)
from fleetctl_adapters.aria.reported import Reported
from fleetctl_adapters.aria.session import (
    CLOSE_FRAME,
    Cancelled,
    Session,
    close_session,
    keepalive_for,
    link_limits,
    open_session,
    robot_limits,
    session_totals,
)
from fleetctl_adapters.aria.settings import AriaSettings
from fleetctl_adapters.aria.sip import Sip, is_sip, parse_sip
from fleetctl_adapters.aria.units import AMIGO_SH, COMMAND_RESOLUTION, RobotModel, rvel_deg_s, vel_mm_s

from fleetctl import ESTOP, AdapterContext, LinkDescription, LinkError, RobotLinkBase, RobotStatus

log = structlog.get_logger(__name__)

_STOP_FRAMES = command(Command.VEL, 0) + command(Command.RVEL, 0)


class AriaRobotLink(RobotLinkBase):
    """A RobotLink that drives an AmigoBot (``amigo`` or ``amigo-sh``) over ARIA.

    :param robot: has ``id``, ``link`` (a pyserial URL: ``/dev/ttyUSB0``,
        ``socket://host:8101``), ``v_max`` (m/s or None), ``w_max`` (rad/s or None).
    :param settings: an :class:`AriaSettings` or a mapping validated into one.
    :param context: the runtime's :class:`fleetctl.AdapterContext`.
    """

    Settings = AriaSettings
    #: What the link offers beyond the RobotLink protocol: ``estop()``.
    capabilities: frozenset[str] = frozenset({ESTOP})

    def __init__(self, robot: Any, settings: AriaSettings | dict | None, context: AdapterContext | Any) -> None:
        super().__init__(str(robot.id))
        self.settings = settings if isinstance(settings, AriaSettings) else AriaSettings.model_validate(settings or {})
        self.url = str(robot.link)
        self._robot_limits = robot_limits(robot, context)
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
        self._saturated = SaturationWarning(self._log, self.settings.baud, self.settings.command_rate_hz)
        self._rx_totals: dict[str, int] = {}
        self._reported = Reported()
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
        v_max, w_max = link_limits(self._session, self._robot_limits)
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
            if rate > self._capacity_hz() * 1.1 + 1:
                self._saturated(rate, self._capacity_hz())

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
            up = self._session is not None and not self.closed
            return self._reported.status(now, up, self.settings.sip_timeout_s, summary(counters), counters)

    def _close(self) -> None:
        self._closing.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(self.settings.close_timeout_s)
            if thread.is_alive():
                self._log.warning("aria.io_thread_stuck", timeout_s=self.settings.close_timeout_s)
        with self._state_lock:
            session, self._session = self._session, None
            self._reported.detail = "closed"
        if session is not None:
            close_session(session)
            self._retire(session)
        self._log.info("aria.closed", **self.link_counters())

    # -- public extras ------------------------------------------------------------

    def describe(self) -> LinkDescription:
        """Setpoints at ``command_rate_hz`` (of the ``capacity_hz`` the byte budget carries), in
        VEL's whole mm/s and RVEL's whole deg/s, followed on the AmigoBot's ramps."""
        return LinkDescription(capacity_hz=self._capacity_hz(), command_rate_hz=self.settings.command_rate_hz,
                               command_timeout_s=self._command_timeout_s, resolution=COMMAND_RESOLUTION,
                               motion=self._dynamics())

    def _dynamics(self) -> Dynamics:
        """The robot's drive after the SETA / SETRA the settings send; before a session
        says which AmigoBot it is, amigo's (amigo-sh differs only in its top speed)."""
        session, s = self._session, self.settings
        drive = DYNAMICS.get(session.model.subclass if session is not None else s.model, DYNAMICS["amigo"])
        return drive.with_ramps(s.trans_accel, s.trans_decel, s.rot_accel, s.rot_decel)

    def _capacity_hz(self) -> float:
        """Full setpoints (VEL + RVEL) per second the link's byte budget carries."""
        return self._budget.rate / SETPOINT_BYTES

    def link_counters(self) -> dict[str, int]:
        """Cumulative counts since construction, summed over every session.

        The link's own (:class:`LinkCounters`: ``sips``, ``refused``, ``write_errors``,
        ``reconnects``, ``lost``, ...), its receiver's (:class:`ReceiverStats`, with
        ``packets`` as ``frames``: ``bad_checksum``, ``resyncs``, ``junk_bytes``,
        ``false_headers``, ``rejected``, ``timeouts``, ...), and ``bytes_written``,
        ``bytes_read``. Cheap enough to call every tick; safe from any thread."""
        out = dict(vars(self.counters))  # int fields: a shallow copy (asdict deep-copies them)
        with self._state_lock:
            totals = dict(self._rx_totals)
            session = self._session
        if session is not None:
            for k, v in session_totals(session).items():
                totals[k] = totals.get(k, 0) + v
        out.update(totals)
        return out

    def _retire(self, session: Session) -> None:
        """Fold a finished session's receiver counters into the link's totals."""
        with self._state_lock:
            for k, v in session_totals(session).items():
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
            last = self._reported.last_sip_t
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
        self._keepalive_s = keepalive_for(session, self.settings)
        with self._state_lock:
            self._setpoint = (0.0, 0.0)
            self._sent, self._last_write, self._next_write = (0, 0), now, now
            self._session = session
            detail = f"{session.model.subclass} {session.identity.name!r} at {self.url}"
            self._reported.start(OdometryTracker(session.model), session.first_sip, now, detail)
        self.counters.sips += 1

    def _take_sip(self, sip: Sip, now: float) -> None:
        with self._state_lock:
            self._reported.take(sip, now)
        self.counters.sips += 1

    def _lose(self, session: Session, exc: LinkError) -> None:
        """The link failed: try to leave the robot stopped, release the port, report lost."""
        self.counters.lost += 1
        self._log.warning("aria.link_lost", error=str(exc))
        with self._state_lock:
            self._session = None
            self._setpoint = (0.0, 0.0)
            self._reported.lose(f"lost: {exc}; reconnecting" if self.settings.reconnect else f"lost: {exc}")
        try:
            # The robot may still hear us: stop it and CLOSE so the next session syncs cleanly.
            session.port.write(_STOP_FRAMES + CLOSE_FRAME)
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
                self._reported.detail = f"lost: {exc}; reconnecting"
            return False
        if self._closing.is_set():
            close_session(session)
            return False
        self.counters.reconnects += 1
        self._start_session(session, time.monotonic())
        self._log.info("aria.reconnected", reconnects=self.counters.reconnects)
        return True

    # -- helpers ------------------------------------------------------------------

    def _make_budget(self, model: RobotModel, sip_period_s: float) -> ByteBudget:
        sips = sip_bytes_per_s(model.sip_frame_bytes, self.settings.sonar, sip_period_s)
        return setpoint_budget(self.settings.baud, self.settings.link_utilization, sips, time.monotonic())

    def _check_command_rate(self) -> None:
        if self.settings.command_rate_hz > self._capacity_hz():
            self._saturated(self.settings.command_rate_hz, self._capacity_hz())



def _wire(setpoint: tuple[float, float]) -> tuple[int, int]:
    """(VEL mm/s, RVEL deg/s) that carry ``setpoint``."""
    return vel_mm_s(setpoint[0]), rvel_deg_s(setpoint[1])
