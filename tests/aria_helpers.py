"""Shared pieces of the ARIA tests: stand-ins for the core's robot and context,
emulator and link factories that always clean up, and a thread-leak check."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
from conftest import wait_until
from fleetctl_adapters.aria import AriaRobotLink, Dynamics

from fleetctl import AdapterContext, MonotonicClock
from tools.amigobot_emulator import AmigoBotEmulator

#: Short timeouts so fault tests finish quickly; the robot's own timing stays real.
FAST = {
    "sip_timeout_s": 0.5,
    "reconnect_backoff_s": 0.1,
    "reconnect_backoff_max_s": 0.4,
    "connect_timeout_s": 3.0,
    "sync_timeout_s": 0.3,
    "config_timeout_s": 0.5,
}
#: A quicker-turning AmigoBot so the square stays short (the driver learns these
#: limits from the CONFIGpac like any others).
QUICK = Dynamics(max_v=0.5, max_w=3.0, accel=1.0, decel=1.0, rot_accel=5.0, rot_decel=5.0)


@dataclass
class Robot:
    """The part of the core's robot config the link reads."""

    id: str
    link: str
    v_max: float | None = None
    w_max: float | None = None


def context() -> AdapterContext:
    return AdapterContext(fleet=None, clock=MonotonicClock())


def drive(lk: AriaRobotLink, v: float, w: float, until: Callable[[], bool], timeout: float) -> bool:
    """Send (v, w) every 10 ms, as the loop does every tick (a link stops a robot whose
    sends stop), until ``until()`` holds (True) or ``timeout`` s pass (False)."""
    return bool(wait_until(lambda: lk.send(v, w) or until(), timeout))


def angle_diff(a: float, b: float) -> float:
    return (a - b + math.pi) % (2 * math.pi) - math.pi


@pytest.fixture
def no_thread_leak() -> Iterator[None]:
    """Fail a test that leaves a thread running."""
    before = set(threading.enumerate())
    yield
    wait_until(lambda: not (set(threading.enumerate()) - before), 3.0)
    leaked = [t.name for t in set(threading.enumerate()) - before]
    assert not leaked, f"threads left running: {leaked}"


@pytest.fixture
def emulator() -> Iterator[Callable[..., AmigoBotEmulator]]:
    """Factory of started emulators (127.0.0.1, ephemeral port unless pty=True), closed after the test."""
    made: list[AmigoBotEmulator] = []

    def make(*args, **kw) -> AmigoBotEmulator:
        emu = AmigoBotEmulator(*args, **kw)
        made.append(emu)
        return emu.start()

    yield make
    for emu in made:
        emu.close()


@pytest.fixture
def link() -> Iterator[Callable[..., AriaRobotLink]]:
    """Factory of links to an emulator (not yet connected), closed after the test."""
    made: list[AriaRobotLink] = []

    def make(emu: AmigoBotEmulator, settings: dict | None = None, **robot) -> AriaRobotLink:
        robot_cfg = Robot(id=robot.pop("id", "a1"), link=emu.url, **robot)
        lk = AriaRobotLink(robot_cfg, {**FAST, **(settings or {})}, context())
        made.append(lk)
        return lk

    yield make
    for lk in made:
        lk.close()


class RawClient:
    """A bare TCP client that speaks only the literal frames of aria-protocol.md."""

    SYNC0 = bytes.fromhex("FAFB03000000")
    SYNC1 = bytes.fromhex("FAFB03010001")
    SYNC2 = bytes.fromhex("FAFB03020002")
    OPEN = bytes.fromhex("FAFB06013B0100023B")
    PULSE = SYNC0
    ENABLE1 = bytes.fromhex("FAFB06043B0100053B")
    VEL200 = bytes.fromhex("FAFB060B3BC800D33B")

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)

    def send(self, *frames: bytes) -> None:
        for f in frames:
            self.sock.sendall(f)

    def recv_for(self, seconds: float, expect: int | None = None) -> bytes:
        """Everything that arrives within ``seconds`` (or as soon as ``expect`` bytes have)."""
        data = b""
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0 and (expect is None or len(data) < expect):
            self.sock.settimeout(left)
            try:
                chunk = self.sock.recv(4096)
            except TimeoutError:
                break
            if not chunk:
                break
            data += chunk
        return data

    def close(self) -> None:
        self.sock.close()
