"""An AmigoBot emulator: the robot side of the ARIA protocol, over TCP or a pty.

Each emulated robot listens on its own TCP port (8101, 8102, ... as MobileSim does;
port 0 picks a free one) or owns a pseudo-terminal whose slave path a driver opens
as a serial port. It answers the SYNC handshake with ``amigo`` or ``amigo-sh``
strings, streams SIPs every 100 ms once OPEN, integrates unicycle motion under the
AmigoBot's speed and acceleration limits (the ARIA adapter's model of the drive,
``fleetctl_adapters.aria.model``), drops bad-checksum packets, stops the
drive after 2 s without a command (and resumes the last setpoints on the next
one), handles CLOSE and new clients, and injects faults on demand.

Motion commands understood: VEL, RVEL (and ROTATE as RVEL), VEL2, STOP, E_STOP,
with SETV/SETRV/SETA/SETRA, ENABLE, SETO, SONAR, CONFIG. Position commands (MOVE,
HEAD, DHEAD) are logged but not executed; no sonar readings are simulated.

The protocol code here is written from docs/aria-protocol.md on its own, not taken
from the driver, so tests that run the driver against it check one against the other.
The drive's dynamics are not protocol: they are the one model the ARIA adapter describes
its robots with, so the preflight predicts what this emulator (and MobileSim) does.

Python::

    with AmigoBotFleet(4, base_port=8101) as fleet:      # or AmigoBotEmulator(port=0)
        fleet[0].true_pose()          # (x m, y m, theta rad), world frame
        fleet[0].commands()           # [ReceivedCommand(t, number, name, arg), ...]
        fleet[0].drop_link()          # faults: restore_link, set_silent, set_delay,
                                      # corrupt, inject, stall, set_battery

Command line (from the project root)::

    python -m tools.amigobot_emulator --robots 4 --base-port 8101 --model amigo-sh
    python -m tools.amigobot_emulator --robots 2 --pty

then type ``help`` for the fault console.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import selectors
import socket
import struct
import sys
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from fleetctl_adapters.aria.model import DYNAMICS, Dynamics

# --- wire format (aria-protocol.md §1) -------------------------------------------------

_FA, _FB = 0xFA, 0xFB
_MAX_COUNT = 200
_CMD_NAMES = {
    0: "SYNC0/PULSE", 1: "SYNC1/OPEN", 2: "SYNC2/CLOSE", 3: "POLLING", 4: "ENABLE", 5: "SETA",
    6: "SETV", 7: "SETO", 8: "MOVE", 9: "ROTATE", 10: "SETRV", 11: "VEL", 12: "HEAD",
    13: "DHEAD", 15: "SAY", 18: "CONFIG", 19: "ENCODER", 21: "RVEL", 22: "DCHEAD", 23: "SETRA",
    28: "SONAR", 29: "STOP", 30: "DIGOUT", 32: "VEL2", 40: "IOREQUEST", 44: "BUMPSTALL",
    50: "HOSTBAUD", 55: "E_STOP", 62: "BATTERYINFO",
}


def wire_checksum(payload: bytes) -> int:
    """Sum of big-endian byte pairs mod 2**16, an odd last byte XORed in."""
    total = 0
    for i in range(0, len(payload) - 1, 2):
        total = (total + payload[i] * 256 + payload[i + 1]) % 65536
    if len(payload) % 2 == 1:
        total ^= payload[len(payload) - 1]
    return total


def wire_frame(payload: bytes) -> bytes:
    """FA FB, count (payload + 2), payload, checksum high byte first."""
    ck = wire_checksum(payload)
    return bytes([_FA, _FB, len(payload) + 2]) + payload + bytes([ck // 256, ck % 256])


_REGIONS = ("header", "length", "payload")


def _corrupt_regions(where: str) -> frozenset[str]:
    """``"header,length"`` -> {"header", "length"}; ``"any"`` is all three."""
    names = {w.strip() for w in where.split(",") if w.strip()}
    if "any" in names:
        names = set(_REGIONS)
    unknown = names - set(_REGIONS)
    if unknown or not names:
        raise ValueError(f"corrupt where: expected header, length, payload or any, got {where!r}")
    return frozenset(names)


def _region(index: int) -> str:
    """Which part of a wire frame byte ``index`` is (checksum counts as payload)."""
    return "header" if index < 2 else "length" if index == 2 else "payload"


def decode_argument(payload: bytes) -> tuple[int, int | str | None]:
    """(command number, argument): int with its sign, str, or None."""
    number, rest = payload[0], payload[1:]
    if len(rest) >= 3 and rest[0] in (0x3B, 0x1B):
        magnitude = rest[1] + 256 * rest[2]
        return number, magnitude if rest[0] == 0x3B else -magnitude
    if len(rest) >= 2 and rest[0] == 0x2B:
        return number, rest[2 : 2 + rest[1]].decode("latin-1")
    return number, None


class Deframer:
    """Finds frames in a byte stream: skips junk before FA FB, drops bad checksums
    and bad counts (rescanning from the byte after the failed FA)."""

    def __init__(self) -> None:
        self.buffer = bytearray()
        self.bad_checksums = 0
        self.bad_counts = 0

    def push(self, data: bytes) -> list[bytes]:
        self.buffer += data
        found: list[bytes] = []
        while True:
            start = self.buffer.find(_FA)
            if start < 0:
                self.buffer.clear()
                return found
            del self.buffer[:start]
            if len(self.buffer) < 3:
                if len(self.buffer) == 2 and self.buffer[1] != _FB:
                    del self.buffer[:1]
                    continue
                return found
            if self.buffer[1] != _FB:
                del self.buffer[:1]
                continue
            count = self.buffer[2]
            if count < 3 or count > _MAX_COUNT:
                self.bad_counts += 1
                del self.buffer[:1]
                continue
            if len(self.buffer) < 3 + count:
                return found
            payload = bytes(self.buffer[3 : 1 + count])
            if wire_checksum(payload) != self.buffer[1 + count] * 256 + self.buffer[2 + count]:
                self.bad_checksums += 1
                del self.buffer[:1]
                continue
            del self.buffer[: 3 + count]
            found.append(payload)


# --- robot models -------------------------------------------------------------------


@dataclass(frozen=True)
class Profile:
    """What differs between the two AmigoBot firmwares (aria-protocol.md, intro and §4)."""

    subclass: str
    dist_conv_mm: float  # mm per SIP position unit
    vel_conv_mm_s: float  # mm/s per SIP wheel-velocity unit
    battery_x10: bool  # the SIP carries BATTERYX10 and CHARGESTATE
    dynamics: Dynamics


PROFILES = {
    "amigo": Profile("amigo", 0.5083, 0.6154, False, DYNAMICS["amigo"]),
    "amigo-sh": Profile("amigo-sh", 1.0, 1.0, True, DYNAMICS["amigo-sh"]),
}
#: Wheel track implied by DiffConvFactor 0.011 (rad/s per mm/s of half the difference).
TRACK_M = 2.0 / 0.011 / 1000.0
_ANGLE_UNIT = 2 * math.pi / 4096


@dataclass(frozen=True)
class ReceivedCommand:
    """One valid packet the robot received: monotonic time (s), number, name, argument."""

    t: float
    number: int
    name: str
    arg: int | str | None


def _wrap(theta: float) -> float:
    return (theta + math.pi) % (2 * math.pi) - math.pi


# --- the robot: protocol state and physics, transport-free --------------------------


class RobotCore:
    """One AmigoBot's server state machine and drive. Thread-safe; time is passed in."""

    def __init__(
        self,
        profile: Profile,
        name: str,
        initial_pose: tuple[float, float, float],
        dynamics: Dynamics,
        watchdog_s: float,
        subclass: str | None,
        battery_v: float,
    ) -> None:
        self.profile, self.name, self.dyn = profile, name, dynamics
        self.subclass = subclass or profile.subclass
        self.watchdog_s = watchdog_s
        self.lock = threading.RLock()
        self.pose = tuple(float(c) for c in initial_pose)
        self.origin = self.pose
        self.v = self.w = 0.0  # actual drive speeds, m/s and rad/s
        self.v_set = self.w_set = 0.0  # last commanded setpoints
        self.sync_step = 0  # next SYNC expected; 3 = synced, waiting for OPEN
        self.is_open = self.motors_enabled = self.sonar_on = False
        self.watchdog_tripped = self.estop_latched = False
        self.last_command_t = 0.0
        self.stalled = {"left": False, "right": False}
        self.battery_v = battery_v
        self.log: list[ReceivedCommand] = []
        self.opens = self.closes = 0
        self.sip_cycle_ms = 100  # reported in the CONFIGpac; the transport sets the real cycle
        self._reset_limits()
        self._t: float | None = None

    def _reset_limits(self) -> None:
        """SETV/SETA and friends revert to the FLASH defaults at CLOSE."""
        self.v_lim, self.w_lim = self.dyn.max_v, self.dyn.max_w
        self.ramps = self.dyn  # SETA / SETRA change these ramps

    # -- packets in ----------------------------------------------------------------

    def receive(self, payload: bytes, now: float) -> list[bytes]:
        """Handle one valid packet; return the frames to answer with at once."""
        number, arg = decode_argument(payload)
        with self.lock:
            self.step(now)
            self.log.append(ReceivedCommand(now, number, _CMD_NAMES.get(number, f"#{number}"), arg))
            if not self.is_open:
                return self._handshake(number)
            self.last_command_t = now
            self.watchdog_tripped = False
            return self._command(number, arg)

    def _handshake(self, number: int) -> list[bytes]:
        if self.sync_step == 3 and number == 1:
            self._open()
            return []
        if number == self.sync_step and number < 3:
            self.sync_step += 1
            if number == 2:
                strings = b"".join(s.encode("latin-1") + b"\0" for s in (self.name, "Pioneer", self.subclass))
                return [wire_frame(b"\x02" + strings)]
            return [wire_frame(bytes([number]))]
        if number == 0:  # a new SYNC0 restarts the handshake
            self.sync_step = 1
            return [wire_frame(b"\x00")]
        self.sync_step = 0  # out of sequence: restart (the specified ARCOS behaviour)
        return []

    def _open(self) -> None:
        self.is_open = True
        self.opens += 1
        self.motors_enabled = False
        self.sonar_on = True
        self.origin = self.pose  # odometry starts at zero
        self.v_set = self.w_set = 0.0
        self.last_command_t = self._t or 0.0

    def place(self, pose: tuple[float, float, float]) -> None:
        """Put the robot at ``pose`` at rest; odometry keeps its reading (encoders
        do not count a carried robot), so the odometry origin moves with it."""
        odo = self.odometry()
        x, y, th = (float(c) for c in pose)
        oth = _wrap(th - odo[2])
        c, s = math.cos(oth), math.sin(oth)
        self.origin = (x - (c * odo[0] - s * odo[1]), y - (s * odo[0] + c * odo[1]), oth)
        self.pose = (x, y, _wrap(th))
        self.v = self.w = self.v_set = self.w_set = 0.0
        self.estop_latched = False

    def close_session(self) -> None:
        """CLOSE (or a simulator client leaving): motors and sonar off, no more SIPs."""
        with self.lock:
            if self.is_open:
                self.closes += 1
            self.is_open = self.motors_enabled = self.sonar_on = False
            self.sync_step = 0
            self.v_set = self.w_set = 0.0
            self.estop_latched = False
            self._reset_limits()

    def _command(self, number: int, arg: int | str | None) -> list[bytes]:
        value = arg if isinstance(arg, int) else None
        if number == 2:
            self.close_session()
        elif number == 4 and value is not None:
            self.motors_enabled = value != 0
        elif number == 7:
            self.origin = self.pose
        elif number == 18:
            return [self._config_frame()]
        elif number == 28 and value is not None:
            self.sonar_on = value != 0
        elif number in (29, 55):
            self.v_set = self.w_set = 0.0
            self.estop_latched = number == 55
        elif value is not None:
            self._setting_or_motion(number, value)
        return []

    def _setting_or_motion(self, number: int, value: int) -> None:
        d = self.dyn
        if number == 5:  # SETA: + accel, - decel, mm/s² (the firmware caps them at the TOP values)
            if value > 0:
                self.ramps = self.ramps.with_ramps(accel=value / 1000.0)
            elif value < 0:
                self.ramps = self.ramps.with_ramps(decel=-value / 1000.0)
        elif number == 23:  # SETRA, deg/s²
            if value > 0:
                self.ramps = self.ramps.with_ramps(rot_accel=math.radians(value))
            elif value < 0:
                self.ramps = self.ramps.with_ramps(rot_decel=math.radians(-value))
        elif number == 6:
            self.v_lim = min(d.max_v, abs(value) / 1000.0)
        elif number == 10:
            self.w_lim = min(d.max_w, math.radians(abs(value)))
        elif self.estop_latched:
            return  # motion commands are ignored until an E_STOP has brought the robot to rest
        elif number == 11:
            self.v_set = value / 1000.0
        elif number in (9, 21):
            self.w_set = math.radians(value)
        elif number == 32:
            self._vel2(value)

    def _vel2(self, value: int) -> None:
        word = value & 0xFFFF
        left, right = word >> 8, word & 0xFF
        left_mm = (left - 256 if left > 127 else left) * 20.0
        right_mm = (right - 256 if right > 127 else right) * 20.0
        self.v_set = (left_mm + right_mm) / 2000.0
        self.w_set = (right_mm - left_mm) / 1000.0 / TRACK_M

    # -- physics ---------------------------------------------------------------------

    def step(self, now: float) -> None:
        """Advance the drive and the pose to ``now`` (s, monotonic), in ≤ 5 ms slices."""
        with self.lock:
            if self._t is None:
                self._t = now
            if self.is_open and not self.watchdog_tripped and now - self.last_command_t > self.watchdog_s:
                self.watchdog_tripped = True
            while self._t < now:
                dt = min(0.005, now - self._t)
                self._slice(dt)
                self._t += dt

    def _targets(self) -> tuple[float, float]:
        if not (self.is_open and self.motors_enabled) or self.watchdog_tripped or self.estop_latched:
            return 0.0, 0.0
        v = max(-self.v_lim, min(self.v_lim, self.v_set))
        w = max(-self.w_lim, min(self.w_lim, self.w_set))
        return v, w

    def _slice(self, dt: float) -> None:
        v_t, w_t = self._targets()
        if self.estop_latched:
            self.v, self.w = self.dyn.halt((self.v, self.w), dt)
            if self.v == 0.0 and self.w == 0.0:
                self.estop_latched = False
        else:
            self.v, self.w = self.ramps.follow((self.v, self.w), (v_t, w_t), dt)
        v, w = self._body_speeds()
        x, y, th = self.pose
        if abs(w) < 1e-9:
            x, y = x + v * dt * math.cos(th), y + v * dt * math.sin(th)
        else:
            r = v / w
            x += r * (math.sin(th + w * dt) - math.sin(th))
            y -= r * (math.cos(th + w * dt) - math.cos(th))
        self.pose = (x, y, _wrap(th + w * dt))

    def wheel_speeds(self) -> tuple[float, float]:
        """Actual (left, right) wheel speeds, m/s: a stalled wheel does not turn."""
        left = 0.0 if self.stalled["left"] else self.v - self.w * TRACK_M / 2
        right = 0.0 if self.stalled["right"] else self.v + self.w * TRACK_M / 2
        return left, right

    def _body_speeds(self) -> tuple[float, float]:
        left, right = self.wheel_speeds()
        return (left + right) / 2, (right - left) / TRACK_M

    # -- packets out -----------------------------------------------------------------

    def odometry(self) -> tuple[float, float, float]:
        """The pose in the odometry frame (origin at OPEN/SETO): x, y m, theta rad."""
        ox, oy, oth = self.origin
        x, y, th = self.pose
        c, s = math.cos(oth), math.sin(oth)
        dx, dy = x - ox, y - oy
        return c * dx + s * dy, -s * dx + c * dy, _wrap(th - oth)

    def sip_frame(self) -> bytes:
        """The standard SIP for the current state (type 0x33 moving, 0x32 stopped)."""
        p = self.profile
        x, y, th = self.odometry()
        th_units = round(th / _ANGLE_UNIT)
        th_units = (th_units + 2048) % 4096 - 2048
        left, right = self.wheel_speeds()
        stall = (0x0001 if self.stalled["left"] else 0) | (0x0100 if self.stalled["right"] else 0)
        flags = (0x0001 if self.motors_enabled else 0) | (0x0002 if self.sonar_on else 0)
        battery = max(0, min(255, round(self.battery_v * 10)))
        moving = left != 0.0 or right != 0.0
        payload = struct.pack(
            "<BHHhhhBHhHBB",
            0x33 if moving else 0x32,
            round(x * 1000 / p.dist_conv_mm) & 0x7FFF,
            round(y * 1000 / p.dist_conv_mm) & 0x7FFF,
            th_units,
            round(left * 1000 / p.vel_conv_mm_s),
            round(right * 1000 / p.vel_conv_mm_s),
            battery,
            stall,
            th_units,  # CONTROL: the heading servo's setpoint; we have no heading servo
            flags,
            0,  # COMPASS
            0,  # no sonar readings
        )
        payload += bytes(5)  # GRIP_STATE, ANPORT, ANALOG, DIGIN, DIGOUT
        if p.battery_x10:
            payload += struct.pack("<HB", battery, 0)  # BATTERYX10, CHARGESTATE
        return wire_frame(payload)

    def _config_frame(self) -> bytes:
        """A CONFIGpac (type 0x20) through the gyro fields, in ARIA's field order."""
        d = self.dyn

        def s(text: str) -> bytes:
            return text.encode("latin-1") + b"\0"

        def i(*values: float) -> bytes:
            return struct.pack(f"<{len(values)}h", *(round(v) for v in values))

        deg = math.degrees
        data = b"\x20" + s("Pioneer") + s(self.subclass) + s("EMU0001") + b"\0"
        # ROTACCTOP / TRANSACCTOP bound accelerations and decelerations alike
        data += i(deg(d.max_w), d.max_v * 1000, deg(d.rot_accel_top), d.accel_top * 1000, 500)
        data += s(self.name)
        data += bytes([self.sip_cycle_ms, 0, 0]) + i(0, 1) + b"\0"  # SIP ms, HOSTBAUD, AUX1BAUD; gripper, front sonar; rear
        data += i(115, 0, self.watchdog_s * 1000) + b"\0"  # LOWBATTERY dV, REVCOUNT, WATCHDOG ms; NORMALMPACS
        data += i(0, 0, 0, 0)  # STALLVAL, STALLCOUNT, JOYVEL, JOYRVEL
        r = self.ramps
        data += i(deg(self.w_lim), self.v_lim * 1000, deg(r.rot_accel), deg(r.rot_decel), 0, 0, 0)
        data += i(r.accel * 1000, r.decel * 1000, 0, 0, 0)
        data += bytes(5) + b"\0" + i(0) + bytes(2) + i(0, 0) + s("E.0") + i(0, 0)
        return wire_frame(data)


# --- one robot on a transport -------------------------------------------------------


class AmigoBotEmulator:
    """One emulated AmigoBot on a TCP port (default) or a pty.

    :param model: ``"amigo"`` or ``"amigo-sh"`` (unit factors, SIP layout, dynamics).
    :param name: robot name sent in the SYNC2 reply.
    :param host, port: TCP address; port 0 picks a free port (see :attr:`port`).
    :param pty: serve a pseudo-terminal instead; :attr:`url` is its slave path.
    :param initial_pose: (x m, y m, theta rad), world frame.
    :param dynamics: drive limits; default the model's.
    :param watchdog_s: stop the drive after this long without a command, s.
    :param sip_period_s: SIP cycle, s.
    :param close_on_disconnect: a TCP client leaving CLOSEs the session (as MobileSim);
        False behaves like a serial bridge: the robot stays OPEN for the next client.
    :param subclass: override the SYNC2 subclass string (to test unknown robots).
    :param battery_v: battery voltage, V.
    :param seed: seed of the fault injector's random numbers.
    """

    def __init__(
        self,
        model: str = "amigo",
        name: str = "Amigo",
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        pty: bool = False,
        initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        dynamics: Dynamics | None = None,
        watchdog_s: float = 2.0,
        sip_period_s: float = 0.1,
        close_on_disconnect: bool = True,
        subclass: str | None = None,
        battery_v: float = 12.5,
        seed: int = 0,
    ) -> None:
        profile = PROFILES[model]
        self.core = RobotCore(
            profile, name, initial_pose, dynamics or profile.dynamics, watchdog_s, subclass, battery_v
        )
        self.sip_period_s = sip_period_s
        self.core.sip_cycle_ms = max(1, min(255, round(sip_period_s * 1000)))
        self.close_on_disconnect = close_on_disconnect
        self._host, self._port, self._use_pty = host, port, pty
        self._rng = random.Random(seed)
        self._deframer = Deframer()
        self._selector = selectors.DefaultSelector()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._master = self._slave = -1
        self.url = ""
        # faults
        self._dropped = self._silent = False
        self._delay_s = 0.0
        self._corrupt_p = 0.0
        self._corrupt_n = 0
        self._corrupt_until = 0.0
        self._corrupt_where = frozenset({"payload"})
        self._dropped_until = math.inf
        self._kick = False
        self.start_pose = tuple(float(c) for c in initial_pose)
        self.frames_corrupted = 0
        self._out: deque[tuple[float, bytes]] = deque()
        self._in: deque[tuple[float, bytes]] = deque()
        # counters
        self.connections = 0
        self.bytes_received = 0
        self.sips_sent = 0
        #: (monotonic s, odometry pose) of every SIP sent: the exact values it encoded.
        self.sip_poses: deque[tuple[float, tuple[float, float, float]]] = deque(maxlen=1000)
        self.rx_times: deque[tuple[float, int]] = deque(maxlen=100_000)

    # -- lifecycle -------------------------------------------------------------------

    def start(self) -> AmigoBotEmulator:
        if self._thread is not None:
            return self
        if self._use_pty:
            self._open_pty()
        else:
            self._open_listener()
        self._thread = threading.Thread(target=self._run, name=f"amigobot-{self.core.name}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and release the port or pty."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._drop_client()
        for sock in (self._listener,):
            if sock is not None:
                sock.close()
        for fd in (self._master, self._slave):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = -1
        self._listener = None
        self._selector.close()

    def __enter__(self) -> AmigoBotEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def port(self) -> int:
        """The TCP port (0 in pty mode)."""
        return self._listener.getsockname()[1] if self._listener else 0

    def _open_listener(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((self._host, self._port))
        sock.listen(2)
        sock.setblocking(False)
        self._listener = sock
        self._selector.register(sock, selectors.EVENT_READ, "accept")
        self.url = f"socket://{self._host}:{self.port}"

    def _open_pty(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo or newline mangling before the driver configures it
        os.set_blocking(self._master, False)
        self._selector.register(self._master, selectors.EVENT_READ, "pty")
        self.url = os.ttyname(self._slave)

    # -- what tests and tools read -------------------------------------------------------

    def true_pose(self) -> tuple[float, float, float]:
        """Where the robot really is: (x m, y m, theta rad), world frame."""
        with self.core.lock:
            self.core.step(time.monotonic())
            return self.core.pose

    def odometry_pose(self) -> tuple[float, float, float]:
        """The exact pose the SIPs encode (before unit rounding), odometry frame."""
        with self.core.lock:
            self.core.step(time.monotonic())
            return self.core.odometry()

    def velocity(self) -> tuple[float, float]:
        """Actual drive speeds (v m/s, w rad/s)."""
        with self.core.lock:
            self.core.step(time.monotonic())
            return self.core._body_speeds()

    def commanded(self) -> tuple[float, float]:
        """Last commanded setpoints (v m/s, w rad/s), before limits and the watchdog."""
        with self.core.lock:
            return self.core.v_set, self.core.w_set

    def commands(self, since: float = -math.inf) -> list[ReceivedCommand]:
        """Every valid packet received (after ``since``, monotonic s), oldest first."""
        with self.core.lock:
            return [c for c in self.core.log if c.t > since]

    def clear_commands(self) -> None:
        with self.core.lock:
            self.core.log.clear()

    @property
    def is_open(self) -> bool:
        return self.core.is_open

    @property
    def motors_enabled(self) -> bool:
        return self.core.motors_enabled

    @property
    def watchdog_tripped(self) -> bool:
        with self.core.lock:
            self.core.step(time.monotonic())
            return self.core.watchdog_tripped

    @property
    def bad_checksums(self) -> int:
        return self._deframer.bad_checksums

    @property
    def client_connected(self) -> bool:
        return self._client is not None

    def wait_for(self, predicate: Callable[[AmigoBotEmulator], bool], timeout: float) -> bool:
        """Poll ``predicate(self)`` every 10 ms until it holds (True) or ``timeout`` s pass (False)."""
        deadline = time.monotonic() + timeout
        while True:
            if predicate(self):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    # -- faults ----------------------------------------------------------------------

    def drop_link(self, seconds: float | None = None) -> None:
        """Cut the link: a TCP client is disconnected and new ones refused; a pty goes
        silent. Lasts ``seconds`` (None: until :meth:`restore_link`)."""
        self._dropped_until = math.inf if seconds is None else time.monotonic() + seconds
        self._dropped = True  # the robot's thread disconnects the client

    def restore_link(self) -> None:
        self._dropped = False

    def disconnect(self) -> None:
        """Close the TCP connection once (a bridge reset); the client may reconnect at once."""
        self._kick = True

    def place(self, pose: tuple[float, float, float]) -> None:
        """Carry the robot to ``pose`` (x m, y m, theta rad, world frame): it stands still,
        its setpoints are zeroed and its odometry reads on as if it had not moved."""
        with self.core.lock:
            self.core.step(time.monotonic())
            self.core.place(pose)

    def reset(self) -> None:
        """Back to the start pose, at rest (a rehearsal can begin again)."""
        self.place(self.start_pose)

    def set_silent(self, silent: bool = True) -> None:
        """Radio out of range: the connection stays up but no byte passes either way."""
        self._silent = silent

    def set_delay(self, seconds: float) -> None:
        """Delay every byte, both ways, by ``seconds``."""
        self._delay_s = max(0.0, seconds)

    def corrupt(self, probability: float = 0.0, count: int = 0, where: str = "payload",
                seconds: float = 0.0) -> None:
        """Flip one bit in outgoing frames: each with ``probability``, the next ``count``,
        and every frame for the next ``seconds``.

        :param where: which bytes may be hit, comma-separated: ``header`` (FA FB),
            ``length`` (the count byte), ``payload`` (type .. checksum), or ``any``.
            A hit header or length makes the client hunt for the next frame (resync).
        """
        self._corrupt_where = _corrupt_regions(where)
        self._corrupt_p, self._corrupt_n = probability, count
        self._corrupt_until = time.monotonic() + seconds if seconds > 0 else 0.0

    def inject(self, data: bytes) -> None:
        """Send raw bytes to the client now (garbage, stray headers, a forged packet)."""
        self._send(bytes(data), raw=True)

    def stall(self, wheel: str | None) -> None:
        """Block ``"left"``, ``"right"`` or ``"both"`` wheels (the SIP stall bits follow); None frees them."""
        with self.core.lock:
            self.core.step(time.monotonic())
            for side in ("left", "right"):
                self.core.stalled[side] = wheel in (side, "both")

    def set_battery(self, volts: float) -> None:
        with self.core.lock:
            self.core.battery_v = volts

    # -- the robot's thread ----------------------------------------------------------

    def _run(self) -> None:
        next_sip = time.monotonic() + self.sip_period_s
        while not self._stop.is_set():
            now = time.monotonic()
            timeout = max(0.0, min(next_sip - now, 0.02))
            for key, _ in self._selector.select(timeout):
                self._on_ready(key.data)
            if self._dropped and time.monotonic() >= self._dropped_until:
                self._dropped = False
            if (self._dropped or self._kick) and self._client is not None:
                self._client_left()
            self._kick = False
            now = time.monotonic()
            self._process_input(now)
            self.core.step(now)
            if now >= next_sip:
                next_sip = max(next_sip + self.sip_period_s, now)
                self._emit_sip()
            self._flush_output(time.monotonic())  # replies and the SIP just queued go now

    def _on_ready(self, what: str) -> None:
        if what == "accept":
            self._accept()
            return
        try:
            data = self._client.recv(4096) if what == "client" else os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if what == "client" and not data:
            self._client_left()
            return
        if data and not (self._silent or self._dropped):
            self._in.append((time.monotonic() + self._delay_s, data))

    def _accept(self) -> None:
        try:
            conn, _ = self._listener.accept()
        except (BlockingIOError, OSError):
            return
        if self._dropped:
            conn.close()
            return
        if self._client is not None:  # a new client replaces the old one (a restarted driver)
            self._client_left()
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._client = conn
        self.connections += 1
        self._deframer.buffer.clear()
        self._selector.register(conn, selectors.EVENT_READ, "client")

    def _client_left(self) -> None:
        """The TCP client went away (or was cut): a simulator CLOSEs, a bridge does not."""
        self._drop_client()
        if self.close_on_disconnect:
            self.core.close_session()

    def _drop_client(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            try:
                self._selector.unregister(client)
            except (KeyError, ValueError):
                pass
            client.close()
        self._out.clear()
        self._in.clear()

    def _process_input(self, now: float) -> None:
        while self._in and self._in[0][0] <= now:
            _, data = self._in.popleft()
            self.bytes_received += len(data)
            self.rx_times.append((now, len(data)))
            for payload in self._deframer.push(data):
                for reply in self.core.receive(payload, time.monotonic()):
                    self._send(reply)

    def _emit_sip(self) -> None:
        with self.core.lock:
            if not self.core.is_open:
                return
            frame = self.core.sip_frame()
            self.sip_poses.append((time.monotonic(), self.core.odometry()))
        self.sips_sent += 1
        self._send(frame)

    def _send(self, frame: bytes, raw: bool = False) -> None:
        if self._silent or self._dropped:
            return
        now = time.monotonic()
        if not raw and (self._corrupt_n > 0 or now < self._corrupt_until
                        or self._rng.random() < self._corrupt_p):
            self._corrupt_n = max(0, self._corrupt_n - 1)
            frame = self._flip_bit(frame)
            self.frames_corrupted += 1
        self._out.append((now + self._delay_s, frame))

    def _flip_bit(self, frame: bytes) -> bytes:
        data = bytearray(frame)
        positions = [i for i in range(len(data)) if _region(i) in self._corrupt_where]
        i = self._rng.choice(positions)
        data[i] ^= 1 << self._rng.randrange(8)
        return bytes(data)

    def _flush_output(self, now: float) -> None:
        while self._out and self._out[0][0] <= now:
            _, data = self._out.popleft()
            self._write(data)

    def _write(self, data: bytes) -> None:
        try:
            if self._client is not None:
                self._client.sendall(data)
            elif self._master >= 0:
                os.write(self._master, data)
        except BlockingIOError:
            pass  # the reader is not keeping up: the bytes are lost, as on a serial line
        except OSError:
            if self._client is not None:
                self._client_left()


# --- a fleet on consecutive ports -----------------------------------------------------


@dataclass
class AmigoBotFleet:
    """N emulated robots on consecutive TCP ports from ``base_port`` (0: free ports),
    or on N ptys; named ``Amigo1..N`` and placed ``spacing`` m apart along x.

    Extra keyword arguments go to every :class:`AmigoBotEmulator`.
    """

    n: int
    base_port: int = 8101
    model: str = "amigo"
    pty: bool = False
    host: str = "127.0.0.1"
    spacing: float = 0.6
    options: dict = field(default_factory=dict)
    robots: list[AmigoBotEmulator] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        for i in range(self.n):
            port = self.base_port + i if self.base_port else 0
            self.robots.append(
                AmigoBotEmulator(
                    self.model, f"Amigo{i + 1}", host=self.host, port=port, pty=self.pty,
                    initial_pose=(i * self.spacing, 0.0, 0.0), seed=i, **self.options,
                )
            )

    @property
    def urls(self) -> list[str]:
        return [r.url for r in self.robots]

    def start(self) -> AmigoBotFleet:
        try:
            for r in self.robots:
                r.start()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        for r in self.robots:
            r.close()

    def __enter__(self) -> AmigoBotFleet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __getitem__(self, i: int) -> AmigoBotEmulator:
        return self.robots[i]

    def __iter__(self) -> Iterator[AmigoBotEmulator]:
        return iter(self.robots)

    def __len__(self) -> int:
        return len(self.robots)


# --- command line ---------------------------------------------------------------------

_HELP = """commands (robot numbers start at 1):
  pose [i]              true pose and commanded velocity
  log i [n]             last n received commands (default 10)
  drop i [SECONDS]      cut the link (TCP client closed, new ones refused) for SECONDS,
                        or until restore i
  restore i             restore the link
  kick i                close the TCP connection once (the client may reconnect)
  silent i on|off       radio out of range
  delay i SECONDS       latency both ways
  corrupt i P [N] [WHERE]
                        flip a bit in each frame sent with probability P (and in the next N);
                        WHERE: payload (default), header, length, any, or a comma list
  corrupt-for i SECONDS [WHERE]
                        flip a bit in every frame sent for SECONDS (WHERE default any)
  stall i left|right|both|none
  battery i VOLTS
  reset [i]             carry robot i (default all) back to its start pose, at rest
  help
  quit"""


_CONSOLE_VERBS = {"pose", "log", "drop", "restore", "kick", "silent", "delay", "corrupt",
                  "corrupt-for", "stall", "battery", "reset"}


def _console_command(fleet: AmigoBotFleet, line: str) -> str | None:
    """Run one console command; return its output, or None to quit."""
    words = line.split()
    if not words:
        return ""
    verb, args = words[0], words[1:]
    if verb in ("quit", "exit"):
        return None
    if verb == "help":
        return _HELP
    if verb not in _CONSOLE_VERBS:
        return f"unknown command {verb!r}; try help"
    robots = fleet.robots if verb in ("pose", "reset") and not args else [fleet[int(args[0]) - 1]]
    rest = args[1:]
    if verb == "reset":
        for r in robots:
            r.reset()
        return "ok"
    if verb == "pose":
        return "\n".join(
            f"{r.core.name}: pose {tuple(round(c, 4) for c in r.true_pose())} commanded "
            f"{tuple(round(c, 3) for c in r.commanded())} open={r.is_open}" for r in robots
        )
    r = robots[0]
    actions: dict[str, Callable[[], object]] = {
        "log": lambda: "\n".join(str(c) for c in r.commands()[-int(rest[0] if rest else 10):]),
        "drop": lambda: r.drop_link(float(rest[0]) if rest else None),
        "restore": r.restore_link,
        "kick": r.disconnect,
        "silent": lambda: r.set_silent(rest[0] == "on"),
        "delay": lambda: r.set_delay(float(rest[0])),
        "corrupt": lambda: r.corrupt(float(rest[0]), int(rest[1]) if len(rest) > 1 else 0,
                                     rest[2] if len(rest) > 2 else "payload"),
        "corrupt-for": lambda: r.corrupt(0.0, 0, rest[1] if len(rest) > 1 else "any",
                                         seconds=float(rest[0])),
        "stall": lambda: r.stall(None if rest[0] == "none" else rest[0]),
        "battery": lambda: r.set_battery(float(rest[0])),
    }
    out = actions[verb]()
    return out if isinstance(out, str) else "ok"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.amigobot_emulator", description=__doc__,
                                 epilog="console " + _HELP,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=1, help="number of robots (default 1)")
    ap.add_argument("--base-port", type=int, default=8101, help="first TCP port; 0 = free ports")
    ap.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    ap.add_argument("--model", choices=sorted(PROFILES), default="amigo")
    ap.add_argument("--pty", action="store_true", help="serve ptys instead of TCP ports")
    ap.add_argument("--watchdog", type=float, default=2.0, help="watchdog, s (default 2)")
    ap.add_argument("--spacing", type=float, default=0.6, help="start spacing along x, m")
    args = ap.parse_args(argv)
    fleet = AmigoBotFleet(
        args.robots, base_port=args.base_port, model=args.model, pty=args.pty, host=args.host,
        spacing=args.spacing, options={"watchdog_s": args.watchdog},
    )
    with fleet:
        for i, r in enumerate(fleet, 1):
            print(f"robot {i} {r.core.name} {args.model} {r.url}", flush=True)
        print("type 'help' for fault commands; Ctrl-C to stop", flush=True)
        try:
            for line in sys.stdin:
                try:
                    out = _console_command(fleet, line)
                except (IndexError, ValueError) as exc:
                    out = f"bad arguments: {exc}"
                if out is None:
                    break
                print(out, flush=True)
            else:
                threading.Event().wait()  # stdin closed (run in the background): serve until killed
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
