"""A Motive-like NatNet server for dry runs and end-to-end tests.

It answers the command channel (NAT_CONNECT, NAT_REQUEST_MODELDEF, keep-alives,
echoes, a few NAT_REQUESTs) and streams NAT_FRAMEOFDATA at a fixed rate, by
multicast or unicast, in a chosen NatNet version (2.5 to 4.2), from a *pose
feed*: a callable returning the current pose of each body. Its frame encoder is
written from the byte tables of natnet.md §3–4, independently of the decoder.

    python -m tools.natnet_streamer --version 4.1 --rate 120 --body amigo1:1 --body amigo2:2

Python:

    with NatNetStreamer({"amigo1": 1}, feed=lambda: {"amigo1": (0.5, 0.2, 1.57)}) as s:
        ...  # point a NatNet client at 127.0.0.1:s.command_port
        s.set_tracked("amigo1", False)   # Motive lost it: params bit 0 cleared, pose kept
        s.kill()                         # Motive is gone: no frames, no replies

Time model: the server's clock is the host's monotonic clock shifted by
``clock_epoch_s`` and counted in ticks of ``clock_frequency`` Hz. A frame's feed is
sampled at its mid-exposure instant and sent ``camera_latency_s +
motive_latency_s`` later, so its three stamps are what they claim to be.
"""

from __future__ import annotations

import argparse
import math
import random
import selectors
import socket
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

# ---------------------------------------------------------------- wire format (natnet.md)

NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST, NAT_RESPONSE = 0, 1, 2, 3
NAT_REQUEST_MODELDEF, NAT_MODELDEF, NAT_FRAMEOFDATA = 4, 5, 7
NAT_DISCONNECT, NAT_KEEPALIVE, NAT_ECHOREQUEST, NAT_ECHORESPONSE = 9, 10, 12, 13
NAT_DISCOVERY, NAT_UNRECOGNIZED_REQUEST = 14, 100

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class BodyState(NamedTuple):
    """One rigid body in one frame: position m and quaternion (qx, qy, qz, qw) in
    Motive's world frame, mean marker error m, tracked = params bit 0."""

    id: int
    position: Vec3
    orientation: Quat
    mean_error: float = 0.0002
    tracked: bool = True


@dataclass
class FrameContent:
    """Everything one encoded frame holds. Ticks are server clock ticks."""

    frame_number: int
    bodies: Sequence[BodyState] = ()
    marker_sets: Sequence[tuple[str, Sequence[Vec3]]] = ()
    other_markers: Sequence[Vec3] = ()
    labeled_markers: Sequence[tuple[int, Vec3, float, int, float]] = ()  # id, pos, size, params, residual
    timecode: int = 0
    timecode_subframe: int = 0
    timestamp: float = 0.0
    mid_exposure: int = 0
    data_received: int = 0
    transmit: int = 0
    precision: tuple[int, int] = (0, 0)
    params: int = 0
    software_latency: float = 0.0


def version_tuple(version: str | Sequence[int]) -> tuple[int, int]:
    """"4.1" or (4, 1, 0, 0) -> (4, 1)."""
    parts = [int(p) for p in (version.split(".") if isinstance(version, str) else version)]
    return parts[0], parts[1] if len(parts) > 1 else 0


def _message(msg_id: int, payload: bytes) -> bytes:
    """Header (uint16 id, uint16 payload length) + payload (§2)."""
    if len(payload) > 0xFFFF:
        raise ValueError(f"payload of {len(payload)} B does not fit a NatNet message")
    return struct.pack("<HH", msg_id, len(payload)) + payload


def _cstring(text: str) -> bytes:
    return text.encode() + b"\0"


def _section(out: bytearray, count: int, body: bytes, counted: bool) -> None:
    """A count (int32), in 4.1+ the body's byte count (int32), then the body (§3.2)."""
    out += struct.pack("<i", count)
    if counted:
        out += struct.pack("<i", len(body))
    out += body


def _rigid_body(body: BodyState, v: tuple[int, int]) -> bytes:
    """§3.3: id, pos, quat; before 3.0 an (empty) marker list; error; params."""
    out = struct.pack("<i3f4f", body.id, *body.position, *body.orientation)
    if v < (3, 0):
        out += struct.pack("<i", 0)  # no per-body markers (ids and sizes are empty too)
    if v >= (2, 0):
        out += struct.pack("<f", body.mean_error)
    if v >= (2, 6):
        out += struct.pack("<h", 1 if body.tracked else 0)
    return out


def _labeled(marker: tuple[int, Vec3, float, int, float], v: tuple[int, int]) -> bytes:
    mid, pos, size, params, residual = marker
    out = struct.pack("<i3ff", mid, *pos, size)
    if v >= (2, 6):
        out += struct.pack("<h", params)
    if v >= (3, 0):
        out += struct.pack("<f", residual)
    return out


def encode_frame(version: str | Sequence[int], frame: FrameContent) -> bytes:
    """A whole NAT_FRAMEOFDATA datagram (§3.2 field table, in order)."""
    v = version_tuple(version)
    counted = v >= (4, 1)
    out = bytearray(struct.pack("<i", frame.frame_number))
    sets = b"".join(_cstring(name) + struct.pack("<i", len(ps)) +
                    b"".join(struct.pack("<3f", *p) for p in ps) for name, ps in frame.marker_sets)
    _section(out, len(frame.marker_sets), sets, counted)
    others = b"".join(struct.pack("<3f", *p) for p in frame.other_markers)
    _section(out, len(frame.other_markers), others, counted)
    _section(out, len(frame.bodies), b"".join(_rigid_body(b, v) for b in frame.bodies), counted)
    if v >= (2, 1):
        _section(out, 0, b"", counted)  # skeletons
    if counted:
        _section(out, 0, b"", counted)  # assets
    if v >= (2, 3):
        labeled = b"".join(_labeled(m, v) for m in frame.labeled_markers)
        _section(out, len(frame.labeled_markers), labeled, counted)
    if v >= (2, 9):
        _section(out, 0, b"", counted)  # force plates
    if v >= (2, 11):
        _section(out, 0, b"", counted)  # devices
    out += _suffix(frame, v)
    return _message(NAT_FRAMEOFDATA, bytes(out))


def _suffix(frame: FrameContent, v: tuple[int, int]) -> bytes:
    out = struct.pack("<f", frame.software_latency) if v < (3, 0) else b""
    out += struct.pack("<II", frame.timecode, frame.timecode_subframe)
    if v >= (2, 7):
        out += struct.pack("<d", frame.timestamp)
    elif v >= (2, 6):
        out += struct.pack("<f", frame.timestamp)
    if v >= (3, 0):
        out += struct.pack("<QQQ", frame.mid_exposure, frame.data_received, frame.transmit)
    if v >= (4, 1):
        out += struct.pack("<II", *frame.precision)
    if v >= (2, 6):
        out += struct.pack("<h", frame.params)
    return out + struct.pack("<i", 0)  # end-of-data tag


def encode_model_definitions(version: str | Sequence[int], bodies: Sequence[tuple[str, int]]) -> bytes:
    """NAT_MODELDEF with one rigid-body description (type 1) per (name, id) (§4)."""
    v = version_tuple(version)
    out = bytearray(struct.pack("<i", len(bodies)))
    for name, body_id in bodies:
        desc = _cstring(name) if v >= (2, 0) else b""
        desc += struct.pack("<ii3f", body_id, -1, 0.0, 0.0, 0.0)  # id, parent, offset
        if v >= (4, 2):
            desc += struct.pack("<4f", 0.0, 0.0, 0.0, 1.0)  # rotation offset
        if v >= (3, 0):
            desc += struct.pack("<i", 0)  # marker count (offsets, labels, names empty)
        out += struct.pack("<i", 1)
        if v >= (4, 1):
            out += struct.pack("<i", len(desc))
        out += desc
    return _message(NAT_MODELDEF, bytes(out))


def encode_server_info(version: str | Sequence[int], *, app_name: str = "Motive",
                       app_version: Sequence[int] = (3, 1, 0, 0), clock_frequency: int = 0,
                       data_port: int = 1511, multicast: bool = True,
                       group: str = "239.255.42.99") -> bytes:
    """NAT_SERVERINFO: 264 B before NatNet 3.0, 279 B from 3.0 on (§1.2)."""
    v = version_tuple(version)
    payload = struct.pack("<256s4B4B", app_name.encode()[:255], *app_version, v[0], v[1], 0, 0)
    if v >= (3, 0):
        payload += struct.pack("<QHB4s", clock_frequency, data_port, int(multicast),
                               socket.inet_aton(group))
    return _message(NAT_SERVERINFO, payload)


# ---------------------------------------------------------------- poses


@dataclass(frozen=True)
class MocapPose:
    """A full Motive pose: position m, quaternion (qx, qy, qz, qw), Motive world frame."""

    position: Vec3
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)
    mean_error: float = 0.0002


#: A pose feed returns, per body name, a MocapPose or a planar (x m, y m, θ rad).
PoseFeed = Callable[[], Mapping[str, "MocapPose | tuple[float, float, float]"]]


def planar_to_mocap(x: float, y: float, theta: float, up_axis: str = "y",
                    height: float = 0.0) -> MocapPose:
    """A level body at control-frame (x, y, θ) whose local +x is its forward axis.

    Y-up: control (x, y, z) is Motive (x, −z, y), and a turn θ about the control's
    up axis is a turn θ about Motive's +Y. Z-up: the frames coincide.
    """
    s, c = math.sin(theta / 2), math.cos(theta / 2)
    if up_axis == "y":
        return MocapPose((x, height, -y), (0.0, s, 0.0, c))
    return MocapPose((x, y, height), (0.0, 0.0, s, c))


# ---------------------------------------------------------------- the server


class SentFrame(NamedTuple):
    """A sent frame: number, host monotonic ns of its mid-exposure and of its
    sending, and the body states it carried."""

    frame_number: int
    mid_ns: int
    send_ns: int
    bodies: list[BodyState]


@dataclass
class _Client:
    address: tuple[str, int]
    last_seen: float = field(default_factory=time.monotonic)


class NatNetStreamer:
    """A Motive stand-in on one host address (127.0.0.1 by default).

    :param bodies: name -> streaming id of every rigid body it knows.
    :param feed: the pose feed (default: bodies standing in a row 0.5 m apart).
    :param version: NatNet version of the stream, "2.5" to "4.2".
    :param multicast: stream to ``group``:``data_port``; else unicast to each client
        that sent NAT_CONNECT (to its command socket, as Motive does).
    :param command_port, data_port: UDP ports; 0 picks free ones (see the properties).
    :param clock_frequency: server tick rate, Hz. ``clock_epoch_s``: how far the server
        clock runs ahead of the host's monotonic clock, s.
    :param unicast_timeout_s: forget a unicast client silent this long (None: never).
    :param loop_frames: play a take of this many frames back in a loop, as Motive's
        playback does: frame numbers run ``first_frame`` .. ``first_frame + loop_frames
        - 1`` and start again, the timestamp is the take's time (it restarts too), frame
        params bit 0x04 (edit mode) is set; the hardware stamps stay live, as they
        are stamped when the frame is sent. None: live, numbers only rise.
    :param position_noise_m, heading_noise_rad: standard deviations of the Gaussian
        noise added to every planar pose (the tracking jitter of a real system).
    :param network_delay_s: extra delay of every frame on its way to the client, s
        (after Motive has stamped it, so it shows as transit latency).
    :param loss: probability that a frame is lost on the wire.
    :param occlusion_rate_hz, occlusion_s: each body is occluded (streamed as not
        tracked) about ``occlusion_rate_hz`` times a second, ``occlusion_s`` each time.
    :param seed: seed of the noise, loss and occlusion random numbers.
    """

    def __init__(self, bodies: Mapping[str, int], feed: PoseFeed | None = None, *,
                 version: str = "3.0", rate_hz: float = 120.0, multicast: bool = False,
                 address: str = "127.0.0.1", command_port: int = 0,
                 group: str = "239.255.42.99", data_port: int = 0,
                 clock_frequency: int = 10_000_000, clock_epoch_s: float = 1000.0,
                 camera_latency_s: float = 0.0045, motive_latency_s: float = 0.0008,
                 up_axis: str = "y", first_frame: int = 1,
                 unicast_timeout_s: float | None = None, app_name: str = "Motive",
                 loop_frames: int | None = None, position_noise_m: float = 0.0,
                 heading_noise_rad: float = 0.0, network_delay_s: float = 0.0,
                 loss: float = 0.0, occlusion_rate_hz: float = 0.0, occlusion_s: float = 0.3,
                 seed: int = 0) -> None:
        if loop_frames is not None and loop_frames < 1:
            raise ValueError(f"loop_frames must be at least 1, got {loop_frames}")
        if not 0.0 <= loss <= 1.0:
            raise ValueError(f"loss is a probability, got {loss}")
        self.loop_frames = loop_frames
        self.first_frame = first_frame
        self.position_noise_m = position_noise_m
        self.heading_noise_rad = heading_noise_rad
        self.network_delay_s = network_delay_s
        self.loss = loss
        self.occlusion_rate_hz = occlusion_rate_hz
        self.occlusion_s = occlusion_s
        self._rng = random.Random(seed)
        self._occluded_until: dict[str, float] = {}
        self._in_flight: deque[tuple[int, bytes]] = deque()  # (due monotonic ns, datagram)
        self.frames_lost = 0
        self.bodies = dict(bodies)
        self.feed = feed or self._row_feed
        self.version = version_tuple(version)
        self.rate_hz = rate_hz
        self.multicast = multicast
        self.address = address
        self.group = group
        self.clock_frequency = clock_frequency
        self.camera_latency_s = camera_latency_s
        self.motive_latency_s = motive_latency_s
        self.up_axis = up_axis
        self.unicast_timeout_s = unicast_timeout_s
        self.app_name = app_name
        self._epoch_ns = int(clock_epoch_s * 1e9)
        self._ports = (command_port, data_port)
        self._untracked: set[str] = set()
        self._absent: set[str] = set()
        self._last_pose: dict[str, MocapPose] = {}
        self._clients: dict[tuple[str, int], _Client] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._streaming = threading.Event()
        self._emitting = threading.Lock()  # held while a frame is made and sent
        self._threads: list[threading.Thread] = []
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._next_frame = first_frame
        self._frames_made = 0
        self.frames_sent = 0
        self.feed_errors = 0
        #: The latest frames sent, for tests: their true mid-exposure and send times.
        self.sent: deque[SentFrame] = deque(maxlen=100_000)
        self.requests: list[int] = []  # message ids received, in order (bounded)

    # ---------------------------------------------------------- public controls

    def start(self, stream: bool = True) -> NatNetStreamer:
        """Bind the sockets, serve the command channel and (if ``stream``) frames."""
        self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._cmd.bind((self.address, self._ports[0]))
        self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # Frames leave from the data port itself. Port 0 reserves a truly free port
        # (SO_REUSEADDR set only after the bind) that clients can still share.
        if self._ports[1]:
            self._data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._data.bind((self.address, self._ports[1]))
        self._data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if self.multicast:
            self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF,
                                  socket.inet_aton(self.address))
            self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            ttl = 0 if self.address.startswith("127.") else 1  # loopback: never leave the host
            self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, ttl)
        if stream:
            self._streaming.set()
        for target, name in ((self._serve, "cmd"), (self._stream, "stream")):
            thread = threading.Thread(target=target, name=f"fleetctl-natnet-streamer-{name}",
                                      daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    @property
    def command_port(self) -> int:
        return self._cmd.getsockname()[1] if self._cmd else self._ports[0]

    @property
    def data_port(self) -> int:
        return self._data.getsockname()[1] if self._data else self._ports[1]

    @property
    def clients(self) -> list[tuple[str, int]]:
        """Addresses of the connected unicast clients."""
        with self._lock:
            return list(self._clients)

    def set_tracked(self, name: str, tracked: bool) -> None:
        """Untracked: params bit 0 is cleared; the last tracked pose is still sent."""
        (self._untracked.discard if tracked else self._untracked.add)(name)

    def set_present(self, name: str, present: bool) -> None:
        """Absent: the body is left out of the frames altogether."""
        (self._absent.discard if present else self._absent.add)(name)

    def stop_stream(self) -> None:
        """Stop sending frames (streaming off in Motive); commands are still answered. When
        this returns no frame is being made: ``sent`` holds the last one."""
        self._streaming.clear()
        with self._emitting:
            pass

    def resume_stream(self) -> None:
        self._streaming.set()

    @property
    def streaming(self) -> bool:
        return self._streaming.is_set()

    def is_hidden(self, name: str) -> str | None:
        """"untracked", "absent" or None: how a body is hidden by set_tracked/set_present."""
        return "absent" if name in self._absent else "untracked" if name in self._untracked else None

    def skip_frames(self, n: int) -> None:
        """Lose the next ``n`` frame numbers on the wire (they are never sent)."""
        with self._lock:
            self._next_frame += n

    def send_raw(self, datagram: bytes) -> None:
        """Send any bytes where frames go (fault injection)."""
        self._send_data(datagram)

    def server_ticks(self, monotonic_ns: int | None = None) -> int:
        """The server clock, in ticks, at a host monotonic time (default: now)."""
        t = time.monotonic_ns() if monotonic_ns is None else monotonic_ns
        return (t + self._epoch_ns) * self.clock_frequency // 1_000_000_000

    def kill(self) -> None:
        """Motive is gone: stop streaming and answering at once, close everything."""
        self.close()

    def close(self) -> None:
        self._stop.set()
        self._streaming.set()  # release a paused stream thread
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads.clear()
        for sock in (self._cmd, self._data, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()

    def __enter__(self) -> NatNetStreamer:
        return self.start() if self._cmd is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------- command channel

    def _serve(self) -> None:
        with selectors.DefaultSelector() as sel:
            sel.register(self._cmd, selectors.EVENT_READ)
            sel.register(self._wake_r, selectors.EVENT_READ)
            while not self._stop.is_set():
                for key, _ in sel.select(0.5):
                    if key.fileobj is self._wake_r:
                        return
                    try:
                        data, peer = self._cmd.recvfrom(65536)
                    except OSError:
                        continue
                    self._answer(data, peer)
                self._forget_silent_clients()

    def _answer(self, data: bytes, peer: tuple[str, int]) -> None:
        if len(data) < 4:
            return
        msg_id, size = struct.unpack_from("<HH", data)
        payload = data[4:4 + size]
        if len(self.requests) < 10_000:
            self.requests.append(msg_id)
        reply = None
        if msg_id == NAT_CONNECT:
            with self._lock:
                self._clients[peer] = _Client(peer)
            reply = self._server_info()
        elif msg_id == NAT_DISCOVERY:
            reply = self._server_info()
        elif msg_id == NAT_REQUEST_MODELDEF:
            reply = encode_model_definitions(self.version, sorted(self.bodies.items(), key=lambda b: b[1]))
        elif msg_id in (NAT_KEEPALIVE, NAT_REQUEST):
            with self._lock:
                if peer in self._clients:
                    self._clients[peer].last_seen = time.monotonic()
            reply = self._response(payload) if msg_id == NAT_REQUEST else None
        elif msg_id == NAT_DISCONNECT:
            with self._lock:
                self._clients.pop(peer, None)
        elif msg_id == NAT_ECHOREQUEST and len(payload) >= 8:
            reply = _message(NAT_ECHORESPONSE, payload[:8] + struct.pack("<Q", self.server_ticks()))
        if reply is not None:
            self._cmd.sendto(reply, peer)

    def _server_info(self) -> bytes:
        return encode_server_info(self.version, app_name=self.app_name,
                                  app_version=(3, 1, 0, 0) if self.version >= (4, 0) else (2, 1, 0, 0),
                                  clock_frequency=self.clock_frequency, data_port=self.data_port,
                                  multicast=self.multicast, group=self.group)

    def _response(self, payload: bytes) -> bytes:
        command = payload.split(b"\0", 1)[0].decode(errors="replace")
        if command == "FrameRate":
            return _message(NAT_RESPONSE, struct.pack("<f", self.rate_hz))
        if command == "Bitstream":
            return _message(NAT_RESPONSE, _cstring(f"Bitstream,{self.version[0]}.{self.version[1]}"))
        return _message(NAT_UNRECOGNIZED_REQUEST, b"")

    def _forget_silent_clients(self) -> None:
        if self.unicast_timeout_s is None:
            return
        horizon = time.monotonic() - self.unicast_timeout_s
        with self._lock:
            for peer in [p for p, c in self._clients.items() if c.last_seen < horizon]:
                del self._clients[peer]

    # ---------------------------------------------------------- frames

    def _stream(self) -> None:
        """Deadline-paced frames: the deadline advances one period per frame."""
        period_ns = int(1e9 / self.rate_hz)
        latency_s = min(self.camera_latency_s + self.motive_latency_s, 0.9 / self.rate_hz)
        deadline = time.monotonic_ns()
        while not self._stop.is_set():
            if not self._streaming.is_set():  # paused: wait, then restart the clock
                self._in_flight.clear()
                self._streaming.wait()
                deadline = time.monotonic_ns()
                continue
            self._deliver_due()
            due = self._in_flight[0][0] if self._in_flight else deadline
            wait = (min(deadline, due) - time.monotonic_ns()) * 1e-9
            if wait > 0 and self._stop.wait(wait):
                return
            if time.monotonic_ns() < deadline:
                continue  # woke for a delayed frame, not for the next one
            with self._emitting:
                if self._streaming.is_set():  # not stopped while this thread waited
                    self._emit(deadline, latency_s)
            deadline += period_ns
            if time.monotonic_ns() - deadline > 10 * period_ns:  # fell far behind: no burst
                deadline = time.monotonic_ns()

    def _emit(self, mid_ns: int, latency_s: float) -> None:
        """Sample the feed at mid-exposure, then send the frame ``latency_s`` later."""
        try:
            poses = self.feed()
        except Exception:  # a broken feed must not stop the stream
            self.feed_errors += 1
            return
        bodies = self._states(poses)
        if self._stop.wait(latency_s):
            return
        with self._lock:
            count = self._next_frame
            self._next_frame += 1
        number, take_time = self._playback(count)
        mid = self.server_ticks(mid_ns)
        received = mid + int(self.camera_latency_s * self.clock_frequency)
        send_ns = time.monotonic_ns()
        content = FrameContent(
            frame_number=number, bodies=bodies,
            timestamp=self._frames_made / self.rate_hz if take_time is None else take_time,
            mid_exposure=mid, data_received=received,
            transmit=max(self.server_ticks(send_ns), received), software_latency=latency_s,
            params=0x04 if self.loop_frames else 0,  # edit mode: playing a take back
        )
        self._frames_made += 1
        datagram = encode_frame(self.version, content)
        if self.loss and self._rng.random() < self.loss:
            self.frames_lost += 1
            return
        self.sent.append(SentFrame(number, mid_ns, send_ns, bodies))
        if self.network_delay_s > 0:
            self._in_flight.append((send_ns + int(self.network_delay_s * 1e9), datagram))
        else:
            self._send_data(datagram)
        self.frames_sent += 1

    def _playback(self, count: int) -> tuple[int, float | None]:
        """(frame number, take time s or None when live) of the ``count``-th frame."""
        if not self.loop_frames:
            return count, None
        k = (count - self.first_frame) % self.loop_frames
        return self.first_frame + k, k / self.rate_hz

    def _deliver_due(self) -> None:
        now = time.monotonic_ns()
        while self._in_flight and self._in_flight[0][0] <= now:
            self._send_data(self._in_flight.popleft()[1])

    def _states(self, poses: Mapping[str, MocapPose | tuple[float, float, float]]) -> list[BodyState]:
        out = []
        for name, body_id in self.bodies.items():
            if name in self._absent or name not in poses:
                continue
            pose = poses[name]
            if not isinstance(pose, MocapPose):
                pose = planar_to_mocap(*self._noisy(pose), up_axis=self.up_axis)
            tracked = name not in self._untracked and not self._occluded(name)
            if tracked:
                self._last_pose[name] = pose
            else:  # Motive keeps sending the last solved pose of a lost body
                pose = self._last_pose.get(name, pose)
            out.append(BodyState(body_id, pose.position, pose.orientation,
                                 pose.mean_error if tracked else 0.0, tracked))
        return out

    def _noisy(self, pose: tuple[float, float, float]) -> tuple[float, float, float]:
        x, y, theta = pose
        if self.position_noise_m > 0:
            x += self._rng.gauss(0.0, self.position_noise_m)
            y += self._rng.gauss(0.0, self.position_noise_m)
        if self.heading_noise_rad > 0:
            theta += self._rng.gauss(0.0, self.heading_noise_rad)
        return x, y, theta

    def _occluded(self, name: str) -> bool:
        """Random occlusions: a Poisson start rate per body, a fixed length each."""
        now = time.monotonic()
        if now < self._occluded_until.get(name, 0.0):
            return True
        if self.occlusion_rate_hz > 0 and self._rng.random() < self.occlusion_rate_hz / self.rate_hz:
            self._occluded_until[name] = now + self.occlusion_s
            return True
        return False

    def _row_feed(self) -> dict[str, tuple[float, float, float]]:
        return {name: (0.5 * k, 0.0, 0.0) for k, name in enumerate(self.bodies)}

    def _send_data(self, datagram: bytes) -> None:
        try:
            if self.multicast:
                self._data.sendto(datagram, (self.group, self.data_port))
                return
            for peer in self.clients:
                self._cmd.sendto(datagram, peer)
        except OSError:
            pass  # a vanished client or a closing socket; UDP loses frames anyway


# ---------------------------------------------------------------- command line


def _circle_feed(names: Sequence[str], radius: float, period_s: float) -> PoseFeed:
    """Bodies spaced evenly on a circle, driving counter-clockwise, facing along it."""
    start = time.monotonic()

    def feed() -> dict[str, tuple[float, float, float]]:
        phase = 2 * math.pi * (time.monotonic() - start) / period_s
        out = {}
        for k, name in enumerate(names):
            a = phase + 2 * math.pi * k / max(len(names), 1)
            out[name] = (radius * math.cos(a), radius * math.sin(a), a + math.pi / 2)
        return out

    return feed


def _parse_body(text: str) -> tuple[str, int]:
    name, _, body_id = text.rpartition(":")
    if not name or not body_id.isdigit():
        raise argparse.ArgumentTypeError(f"expected NAME:ID, got {text!r}")
    return name, int(body_id)


def add_mocap_options(parser: argparse.ArgumentParser) -> None:
    """The mocap imperfections, shared by this tool and the fake lab."""
    g = parser.add_argument_group("mocap imperfections")
    g.add_argument("--noise-position", type=float, default=0.0, metavar="M",
                   help="std of Gaussian noise on each position axis, m (0)")
    g.add_argument("--noise-heading", type=float, default=0.0, metavar="RAD",
                   help="std of Gaussian noise on the heading, rad (0)")
    g.add_argument("--latency", type=float, default=0.0, metavar="S",
                   help="extra network delay of every frame, s (0; Motive's own ~5 ms "
                        "system latency is always there)")
    g.add_argument("--loss", type=float, default=0.0, metavar="P",
                   help="probability that a frame is lost (0)")
    g.add_argument("--occlusion-rate", type=float, default=0.0, metavar="PER_S",
                   help="occlusions per body per second: the body is streamed as not tracked (0)")
    g.add_argument("--occlusion-time", type=float, default=0.3, metavar="S",
                   help="length of each occlusion, s (0.3)")
    g.add_argument("--loop", type=int, default=None, metavar="FRAMES",
                   help="play back a take of FRAMES frames in a loop, as Motive's playback "
                        "(frame numbers and timestamps restart every loop)")
    g.add_argument("--seed", type=int, default=0, help="seed of the random imperfections (0)")


def mocap_options(args: argparse.Namespace) -> dict:
    """NatNetStreamer keyword arguments from :func:`add_mocap_options`' options."""
    return {"position_noise_m": args.noise_position, "heading_noise_rad": args.noise_heading,
            "network_delay_s": args.latency, "loss": args.loss,
            "occlusion_rate_hz": args.occlusion_rate, "occlusion_s": args.occlusion_time,
            "loop_frames": args.loop, "seed": args.seed}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.natnet_streamer", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", default="3.0", help="NatNet version, 2.5 to 4.2 (3.0)")
    parser.add_argument("--rate", type=float, default=120.0, help="frames per second (120)")
    parser.add_argument("--address", default="127.0.0.1", help="address to serve on (127.0.0.1)")
    parser.add_argument("--command-port", type=int, default=1510, help="command port (1510)")
    parser.add_argument("--data-port", type=int, default=1511, help="multicast data port (1511)")
    parser.add_argument("--multicast", action="store_true", help="multicast instead of unicast")
    parser.add_argument("--group", default="239.255.42.99", help="multicast group")
    parser.add_argument("--body", type=_parse_body, action="append", metavar="NAME:ID",
                        help="a rigid body (repeatable; default amigo1:1 .. amigo4:4)")
    parser.add_argument("--untracked", action="append", default=[], metavar="NAME",
                        help="stream this body as not tracked")
    parser.add_argument("--motion", choices=("static", "circle"), default="circle",
                        help="bodies still in a row, or driving round a circle (circle)")
    parser.add_argument("--radius", type=float, default=1.0, help="circle radius, m")
    parser.add_argument("--period", type=float, default=30.0, help="circle lap time, s")
    parser.add_argument("--up-axis", choices=("y", "z"), default="y",
                        help="Motive's up axis (y, its default)")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many s")
    add_mocap_options(parser)
    args = parser.parse_args(argv)
    bodies = dict(args.body or [(f"amigo{k}", k) for k in range(1, 5)])
    feed = _circle_feed(list(bodies), args.radius, args.period) if args.motion == "circle" else None
    streamer = NatNetStreamer(
        bodies, feed, version=args.version, rate_hz=args.rate, multicast=args.multicast,
        address=args.address, command_port=args.command_port, group=args.group,
        data_port=args.data_port, up_axis=args.up_axis, **mocap_options(args),
    )
    for name in args.untracked:
        streamer.set_tracked(name, False)
    with streamer.start():
        mode = f"multicast {args.group}:{streamer.data_port}" if args.multicast else "unicast"
        print(f"NatNet {args.version} on {args.address}:{streamer.command_port}, {mode}, "
              f"{args.rate:g} Hz, bodies {bodies}", file=sys.stderr)
        try:
            threading.Event().wait(args.duration)  # None: until Ctrl-C
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
