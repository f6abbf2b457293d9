"""Shared test code for the NatNet tests: the real captures, a stand-in fleet, and
a test-side frame / model-definition encoder.

The encoder here is written from natnet.md's byte tables (§3.2, §3.3, §4) and
shares nothing with the decoder under test or with the streamer's encoder: it
writes field by field through a tiny :class:`Writer`, one table row per call.
"""

from __future__ import annotations

import struct
import types
from pathlib import Path

from conftest import CEILING_S

from fleetctl import AdapterContext, MonotonicClock

NATNET_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "natnet"
V3 = NATNET_DATA / "python_natnet" / "test_data"
V3_DEV = NATNET_DATA / "python_natnet_dev" / "test_data"
OPTIRX = NATNET_DATA / "natnet-decode_optirx" / "tests" / "data"

#: The real NatNet 3.0 frames (Motive 2.1).
REAL_V3_FRAMES = ("mocapframe_packet_v3.bin", "mocapframe_packet_occluded_v3.bin")


def capture(path: Path | str) -> bytes:
    """The bytes of one capture, by path relative to the data folder or absolute."""
    return (NATNET_DATA / path).read_bytes()


def real_v3_frames() -> list[bytes]:
    return [(V3 / name).read_bytes() for name in REAL_V3_FRAMES]


def all_real_datagrams() -> list[bytes]:
    """Every captured datagram (frames, model definitions, server info, commands)."""
    return [p.read_bytes() for p in sorted(NATNET_DATA.rglob("*.bin"))]


def fake_context(*bodies: str | None) -> AdapterContext:
    """An AdapterContext whose fleet has one robot per ``body`` (None: body unset)."""
    robots = [types.SimpleNamespace(id=f"R{k + 1}", body=b) for k, b in enumerate(bodies)]
    return AdapterContext(fleet=types.SimpleNamespace(robots=robots), clock=MonotonicClock())


# ---------------------------------------------------------------------- test-side encoder


class Writer:
    """Little-endian, packed field writer (natnet.md §3.1)."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def i32(self, v: int) -> Writer:
        self.buf += struct.pack("<i", v)
        return self

    def u32(self, v: int) -> Writer:
        self.buf += struct.pack("<I", v)
        return self

    def i16(self, v: int) -> Writer:
        self.buf += struct.pack("<h", v)
        return self

    def u64(self, v: int) -> Writer:
        self.buf += struct.pack("<Q", v)
        return self

    def f32(self, *vs: float) -> Writer:
        for v in vs:
            self.buf += struct.pack("<f", v)
        return self

    def f64(self, v: float) -> Writer:
        self.buf += struct.pack("<d", v)
        return self

    def cstr(self, s: str) -> Writer:
        self.buf += s.encode() + b"\0"
        return self

    def raw(self, b: bytes) -> Writer:
        self.buf += b
        return self


def _rb(w: Writer, body: dict) -> None:
    """§3.3, NatNet ≥ 3.0: id, x y z, qx qy qz qw, mean error, params (38 bytes)."""
    w.i32(body["id"]).f32(*body["pos"]).f32(*body["quat"]).f32(body["error"]).i16(body["params"])


def build_frame(minor4: int, c: dict) -> bytes:
    """A NatNet 4.<minor4> NAT_FRAMEOFDATA from content ``c`` (table §3.2, row by row).

    4.0 has the 3.x layout; 4.1+ adds a byte count after every section count,
    the assets section and the precision timestamp.
    """
    counted = minor4 >= 1
    w = Writer().i32(c["frame_number"])

    def section(items: list, write_item) -> None:
        body = Writer()
        for item in items:
            write_item(body, item)
        w.i32(len(items))
        if counted:
            w.i32(len(body.buf))
        w.raw(bytes(body.buf))

    def marker_set(b: Writer, ms) -> None:
        b.cstr(ms[0]).i32(len(ms[1]))
        for p in ms[1]:
            b.f32(*p)

    def skeleton(b: Writer, sk) -> None:
        b.i32(sk[0]).i32(len(sk[1]))
        for bone in sk[1]:
            _rb(b, bone)

    def asset(b: Writer, a) -> None:
        b.i32(a["id"]).i32(len(a["bodies"]))
        for body in a["bodies"]:
            _rb(b, body)
        b.i32(len(a["markers"]))
        for m in a["markers"]:
            b.i32(m["id"]).f32(*m["pos"]).f32(m["size"]).i16(m["params"]).f32(m["residual"])

    def labeled(b: Writer, m) -> None:
        b.i32(m["id"]).f32(*m["pos"]).f32(m["size"]).i16(m["params"]).f32(m["residual"])

    def analog(b: Writer, a) -> None:
        b.i32(a[0]).i32(len(a[1]))
        for channel in a[1]:
            b.i32(len(channel)).f32(*channel)

    section(c.get("marker_sets", []), marker_set)
    section(c.get("other_markers", []), lambda b, p: b.f32(*p))
    section(c["bodies"], _rb)
    section(c.get("skeletons", []), skeleton)
    if counted:
        section(c.get("assets", []), asset)
    section(c.get("labeled", []), labeled)
    section(c.get("force_plates", []), analog)
    section(c.get("devices", []), analog)
    w.u32(c.get("timecode", 0)).u32(c.get("subframe", 0)).f64(c["timestamp"])
    w.u64(c["mid"]).u64(c["received"]).u64(c["transmit"])
    if counted:
        w.u32(c.get("precision_s", 0)).u32(c.get("precision_frac", 0))
    w.i16(c.get("params", 0)).i32(0)
    return struct.pack("<HH", 7, len(w.buf)) + bytes(w.buf)


def build_model_definitions(minor4: int, datasets: list[tuple]) -> bytes:
    """A NatNet 4.<minor4> NAT_MODELDEF (table §4). Datasets:
    ("rigid_body", name, id, parent, offset, rotation, [(offset, label, name), ...]),
    ("marker_set", name, [names]), ("camera", name, pos, quat), ("raw", type, bytes).
    """
    w = Writer().i32(len(datasets))
    for ds in datasets:
        body = Writer()
        kind = ds[0]
        if kind == "rigid_body":
            _, name, rb_id, parent, offset, rotation, markers = ds
            body.cstr(name).i32(rb_id).i32(parent).f32(*offset)
            if minor4 >= 2:
                body.f32(*rotation)
            body.i32(len(markers))
            for m in markers:
                body.f32(*m[0])
            for m in markers:
                body.i32(m[1])
            for m in markers:
                body.cstr(m[2])  # marker names: 4.0+
            type_id = 1
        elif kind == "marker_set":
            body.cstr(ds[1]).i32(len(ds[2]))
            for n in ds[2]:
                body.cstr(n)
            type_id = 0
        elif kind == "camera":
            body.cstr(ds[1]).f32(*ds[2]).f32(*ds[3])
            type_id = 5
        else:  # ("raw", type, bytes): any dataset body, e.g. of a type we do not know
            type_id = ds[1]
            body.raw(ds[2])
        w.i32(type_id)
        if minor4 >= 1:
            w.i32(len(body.buf))
        w.raw(bytes(body.buf))
    return struct.pack("<HH", 5, len(w.buf)) + bytes(w.buf)


def real_v3_content() -> dict:
    """The content of the real frame 162734, read at the offsets of natnet.md §3.7
    with plain struct calls (not with the decoder under test)."""
    p = (V3 / "mocapframe_packet_v3.bin").read_bytes()
    other = [struct.unpack_from("<3f", p, 16 + 12 * k) for k in range(5)]
    rb = struct.unpack_from("<i3f4ffh", p, 80)
    labeled = []
    for k in range(6):
        mid, x, y, z, size, params, residual = struct.unpack_from("<i3ffhf", p, 126 + 26 * k)
        labeled.append({"id": mid, "pos": (x, y, z), "size": size, "params": params,
                        "residual": residual})
    tc, sub, ts, mid, rcv, tx, params = struct.unpack_from("<IIdQQQh", p, 290)
    return {
        "frame_number": struct.unpack_from("<i", p, 4)[0],
        "other_markers": other,
        "bodies": [{"id": rb[0], "pos": rb[1:4], "quat": rb[4:8], "error": rb[8], "params": rb[9]}],
        "labeled": labeled,
        "timecode": tc, "subframe": sub, "timestamp": ts,
        "mid": mid, "received": rcv, "transmit": tx, "params": params,
    }


# ---------------------------------------------------------------------- loopback helpers


def wait_for(predicate, timeout: float = CEILING_S, what: str = "condition") -> None:
    """Poll ``predicate`` until true; fail the test after ``timeout`` seconds (a ceiling of
    minutes by default: a loaded host is slow, not wrong)."""
    import threading
    import time

    deadline = time.monotonic() + timeout
    pause = threading.Event()
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        pause.wait(0.005)


def require_loopback_multicast() -> None:
    """Fail (not skip) when loopback does not carry multicast: on this project's machines,
    CI's included, it does, so a failure here means the test cannot show what it claims."""
    problem = loopback_multicast_problem()
    assert problem is None, f"this machine's loopback does not carry multicast: {problem}"


def loopback_multicast_problem(group: str = "239.255.42.99") -> str | None:
    """None if this machine's loopback carries multicast (probed with an ephemeral
    port, TTL 0, interface 127.0.0.1), else why not."""
    import select
    import socket

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx.bind(("127.0.0.1", 0))
        tx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        port = tx.getsockname()[1]
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        rx.bind(("", port))
        rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                      socket.inet_aton(group) + socket.inet_aton("127.0.0.1"))
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        for _ in range(3):
            tx.sendto(b"probe", (group, port))
            if select.select([rx], [], [], 0.5)[0]:
                return None if rx.recv(16) == b"probe" else "unexpected datagram"
        return "a multicast datagram sent on 127.0.0.1 never arrived"
    except OSError as exc:
        return f"loopback multicast unavailable: {exc}"
    finally:
        tx.close()
        rx.close()
