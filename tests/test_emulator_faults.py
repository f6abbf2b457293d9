"""The AmigoBot emulator seen from the wire: its CONFIGpac decoded as a real ARIA
client decodes it, its corruption fault (header and length bytes too) and the
link faults the fake lab drives.

The client side here is written from aria-protocol.md alone (the ready-made frames
of §1, the checksum algorithm, the CONFIGpac field order of §2), not from the
emulator's encoder. Real TCP on 127.0.0.1; every wait is bounded.
"""

from __future__ import annotations

import math
import socket
import struct
import time

import pytest
from conftest import CEILING_S
from conftest import wait_until as poll
from fleetctl_adapters.aria.receiver import PacketReceiver

from tools.amigobot_emulator import AmigoBotEmulator

# Ready-made frames of aria-protocol.md §1 / §2.
SYNC0 = bytes.fromhex("FA FB 03 00 00 00")
SYNC1 = bytes.fromhex("FA FB 03 01 00 01")
SYNC2 = bytes.fromhex("FA FB 03 02 00 02")
OPEN_ARIA = bytes.fromhex("FA FB 06 01 3B 01 00 02 3B")
CONFIG_1 = bytes.fromhex("FA FB 06 12 3B 01 00 13 3B")
PULSE = SYNC0


def checksum(payload: bytes) -> int:
    """aria-protocol.md §1: big-endian pairs summed mod 2**16, an odd last byte XORed."""
    c, i, n = 0, 0, len(payload)
    while n > 1:
        c = (c + (payload[i] << 8 | payload[i + 1])) & 0xFFFF
        i += 2
        n -= 2
    if n == 1:
        c ^= payload[i]
    return c


def command(number: int, value: int) -> bytes:
    """A command with an int argument: 0x3B + LE value, or 0x1B + LE magnitude."""
    payload = bytes([number, 0x3B if value >= 0 else 0x1B]) + struct.pack("<H", abs(value))
    c = checksum(payload)
    return bytes([0xFA, 0xFB, len(payload) + 2]) + payload + bytes([c >> 8, c & 0xFF])


def wait_until(predicate, timeout: float = CEILING_S, what: str = "condition"):
    value = poll(predicate, timeout, step=0.005)
    if not value:
        raise AssertionError(f"timed out waiting for {what}")
    return value


class RawClient:
    """A TCP client that keeps every byte received and parses frames by §1 and §5."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        self.sock.setblocking(False)
        self.data = bytearray()
        self.closed = False

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def pump(self) -> None:
        try:
            while chunk := self.sock.recv(65536):
                self.data += chunk
            self.closed = True  # b"": the robot closed the connection
        except BlockingIOError:
            pass
        except OSError:
            self.closed = True

    def frames(self) -> list[bytes]:
        """Payloads of the checksum-valid frames received so far."""
        self.pump()
        out, d, i = [], self.data, 0
        while i + 3 <= len(d):
            if d[i] == 0xFA and d[i + 1] == 0xFB and 3 <= d[i + 2] <= 200 and i + 3 + d[i + 2] <= len(d):
                n = d[i + 2]
                payload = bytes(d[i + 3 : i + 1 + n])
                if checksum(payload) == d[i + 1 + n] << 8 | d[i + 2 + n]:
                    out.append(payload)
                    i += 3 + n
                    continue
            i += 1
        return out

    def wait_frame(self, type_byte: int, after: int = 0, timeout: float = 3.0) -> bytes:
        def find():
            return next((f for f in self.frames()[after:] if f[0] == type_byte), None)
        return wait_until(find, timeout, f"a frame of type {type_byte:#x}")

    def open_session(self) -> None:
        """SYNC0-1-2 then OPEN, as ARIA does (§2)."""
        for step, frame in enumerate((SYNC0, SYNC1, SYNC2)):
            n = len(self.frames())
            self.send(frame)
            self.wait_frame(step, after=n)
        self.send(OPEN_ARIA)
        self.wait_frame(0x32)  # SIPs flow once OPEN

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def robot():
    made = []

    def make(model: str = "amigo", **kw) -> AmigoBotEmulator:
        r = AmigoBotEmulator(model, "Amigo1", port=0, **kw).start()
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


@pytest.fixture
def client():
    made = []

    def make(port: int) -> RawClient:
        c = RawClient(port)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def parse_configpac(payload: bytes) -> dict:
    """Fields in ARIA's order (aria-protocol.md §2, CONFIGpac), through GYROCCW."""
    assert payload[0] == 0x20
    fields = [
        ("robot_type", "str"), ("subtype", "str"), ("serial", "str"), ("four_mots", "byte"),
        ("ROTVELTOP", "int"), ("TRANSVELTOP", "int"), ("ROTACCTOP", "int"), ("TRANSACCTOP", "int"),
        ("PWMMAX", "int"), ("name", "str"), ("SIP", "byte"), ("HOSTBAUD", "byte"),
        ("AUX1BAUD", "byte"), ("HASGRIPPER", "int"), ("FRONTSONAR", "int"), ("REARSONAR", "byte"),
        ("LOWBATTERY", "int"), ("REVCOUNT", "int"), ("WATCHDOG", "int"), ("NORMALMPACS", "byte"),
        ("STALLVAL", "int"), ("STALLCOUNT", "int"), ("JOYVEL", "int"), ("JOYRVEL", "int"),
        ("ROTVELMAX", "int"), ("TRANSVELMAX", "int"), ("ROTACC", "int"), ("ROTDECEL", "int"),
        ("ROTKP", "int"), ("ROTKV", "int"), ("ROTKI", "int"), ("TRANSACC", "int"),
        ("TRANSDECEL", "int"), ("TRANSKP", "int"), ("TRANSKV", "int"), ("TRANSKI", "int"),
        ("FRONTBUMPS", "byte"), ("REARBUMPS", "byte"), ("CHARGER", "byte"), ("SONARCYCLE", "byte"),
        ("AUTOBAUD", "byte"), ("HASGYRO", "byte"), ("DRIFTFACTOR", "int"), ("AUX2BAUD", "byte"),
        ("AUX3BAUD", "byte"), ("TICKSMM", "int"), ("SHUTDOWNVOLTS", "int"), ("version", "str"),
        ("GYROCW", "int"), ("GYROCCW", "int"),
    ]
    out, off = {}, 1
    for name, kind in fields:
        if kind == "str":
            end = payload.index(b"\0", off)
            out[name], off = payload[off:end].decode("latin-1"), end + 1
        elif kind == "byte":
            out[name], off = payload[off], off + 1
        else:
            out[name], off = struct.unpack_from("<h", payload, off)[0], off + 2
    out["_left"] = len(payload) - off  # newer optional fields, if any
    return out


@pytest.mark.parametrize("model", ["amigo", "amigo-sh"])
def test_configpac_tops_cover_the_working_accelerations_and_decelerations(robot, client, model):
    r = robot(model)
    c = client(r.port)
    c.open_session()
    n = len(c.frames())
    c.send(CONFIG_1)
    cfg = parse_configpac(c.wait_frame(0x20, after=n))
    assert (cfg["robot_type"], cfg["subtype"], cfg["name"]) == ("Pioneer", model, "Amigo1")
    assert cfg["_left"] == 0  # every byte accounted for by the documented order
    # What ARIA caps against: setTransDecel/setRotDecel must not exceed the TOP values.
    assert cfg["TRANSACCTOP"] >= max(cfg["TRANSACC"], cfg["TRANSDECEL"]) > 0
    assert cfg["ROTACCTOP"] >= max(cfg["ROTACC"], cfg["ROTDECEL"]) > 0
    assert cfg["TRANSVELTOP"] >= cfg["TRANSVELMAX"] > 0
    assert cfg["ROTVELTOP"] >= cfg["ROTVELMAX"] > 0
    # MobileSim's AmigoBot decelerates at 0.75 m/s² and 2.5 rad/s² (aria-protocol.md §3)
    assert cfg["TRANSDECEL"] == 750 and cfg["ROTDECEL"] == round(math.degrees(2.5))
    assert cfg["WATCHDOG"] == 2000 and cfg["SIP"] == 100

    # SETA / SETRA far above the tops are clipped to them, as the firmware does.
    for frame in (command(5, 5000), command(5, -5000), command(23, 2000), command(23, -2000)):
        c.send(frame)
    n = len(c.frames())
    c.send(CONFIG_1)
    clipped = parse_configpac(c.wait_frame(0x20, after=n))
    assert clipped["TRANSACC"] == clipped["TRANSDECEL"] == cfg["TRANSACCTOP"]
    assert clipped["ROTACC"] == clipped["ROTDECEL"] == cfg["ROTACCTOP"]


def _stationary_sip(c: RawClient) -> bytes:
    """The whole wire frame of the SIP a robot at rest sends every cycle (all identical)."""
    payload = c.wait_frame(0x32)
    ck = checksum(payload)
    frame = bytes([0xFA, 0xFB, len(payload) + 2]) + payload + bytes([ck >> 8, ck & 0xFF])
    wait_until(lambda: (c.pump(), c.data.count(frame) >= 2)[1], what="two identical SIPs")
    return frame


@pytest.mark.parametrize("where, hit", [("header", {0, 1}), ("length", {2}),
                                        ("header,length", {0, 1, 2})])
def test_corruption_hits_header_and_length_bytes_and_the_client_resyncs(robot, client, where, hit):
    r = robot()
    c = client(r.port)
    c.open_session()
    sip = _stationary_sip(c)
    start = c.data.rfind(sip) + len(sip)  # a frame boundary; SIPs only from here on
    r.corrupt(0.0, count=6, where=where)
    # six corrupted SIPs, then intact ones again
    wait_until(lambda: (c.pump(), len(c.data) - start >= 10 * len(sip))[1], what="ten SIPs")
    stream = bytes(c.data[start:])
    # SIPs of a robot at rest are identical, so the stream is a run of fixed-size chunks;
    # align on the first intact one after the corrupted run
    chunks = [stream[k : k + len(sip)] for k in range(0, len(stream) - len(sip) + 1, len(sip))]
    bad_at = [k for k, ch in enumerate(chunks) if ch != sip]
    assert len(bad_at) == 6 and bad_at == list(range(bad_at[0], bad_at[0] + 6))  # one run
    bad = [chunks[k] for k in bad_at]
    for ch in bad:
        diff = [i for i in range(len(sip)) if ch[i] != sip[i]]
        assert len(diff) == 1 and diff[0] in hit  # one bit, in the bytes asked for
        assert (ch[diff[0]] ^ sip[diff[0]]).bit_count() == 1
    assert chunks[-1] == sip

    # A receiver that resyncs (adapters/aria) loses exactly the hit frames, nothing more.
    rx = PacketReceiver()
    payloads = rx.feed(stream, now=0.0) + rx.feed(b"", now=10.0) + rx.feed(sip, now=10.0)
    assert payloads.count(sip[3:-2]) == len(chunks) - 6 + 1


def test_corruption_for_a_while_then_clean_frames(robot, client):
    r = robot()
    c = client(r.port)
    c.open_session()
    sip = _stationary_sip(c)
    r.corrupt(seconds=0.35, where="any")
    t0 = time.monotonic()
    wait_until(lambda: r.frames_corrupted >= 3, what="corrupted frames")
    wait_until(lambda: time.monotonic() - t0 > 0.35 and len(c.frames()) and
               c.data.endswith(sip * 2), timeout=3, what="clean SIPs after the corruption window")
    assert 3 <= r.frames_corrupted <= 5  # 0.35 s of a 10 Hz SIP stream
    with pytest.raises(ValueError):
        r.corrupt(1.0, where="checksum-only")


def test_disconnect_closes_the_connection_and_allows_a_new_one(robot, client):
    r = robot()
    c = client(r.port)
    c.open_session()
    r.disconnect()
    wait_until(lambda: (c.pump(), c.closed)[1], what="the connection closed")
    c2 = client(r.port)
    c2.open_session()  # a restarted driver gets straight back in
    assert r.connections == 2


def test_drop_link_for_a_while_refuses_then_accepts(robot, client):
    r = robot()
    c = client(r.port)
    c.open_session()
    r.drop_link(1.5)
    wait_until(lambda: (c.pump(), c.closed)[1], what="the connection closed")
    refused = client(r.port)  # accepted by the kernel, closed by the robot at once (only while dropped)
    wait_until(lambda: (refused.pump(), refused.closed)[1], what="the new client refused")
    wait_until(lambda: not r._dropped, what="the drop to end")
    c3 = client(r.port)
    c3.open_session()


def test_reset_carries_the_robot_home_and_odometry_reads_on(robot, client):
    r = robot(initial_pose=(1.0, 2.0, 0.5))
    c = client(r.port)
    c.open_session()
    c.send(command(4, 1))  # ENABLE
    c.send(command(11, 300))  # VEL 300 mm/s
    wait_until(lambda: math.dist(r.true_pose()[:2], (1.0, 2.0)) > 0.05, what="the robot to move")
    odo = r.odometry_pose()
    r.reset()
    assert r.true_pose() == pytest.approx((1.0, 2.0, 0.5), abs=1e-9)
    assert r.velocity() == (0.0, 0.0) and r.commanded() == (0.0, 0.0)
    assert r.odometry_pose() == pytest.approx(odo, abs=1e-3)  # encoders do not count a carry
