"""The NatNet transport: command-channel handshake and the receive thread
(natnet.md §1).

``NatNetClient`` owns its sockets and one thread. The thread waits on the
command socket (replies, and frames in unicast), the multicast data socket and a
wake-up socket, decodes every datagram and hands frames and model definitions to
callbacks. It never raises: bad datagrams are counted by the decoder, socket
errors here.
"""

from __future__ import annotations

import selectors
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import structlog
from fleetctl_adapters.natnet.decode import FrameOfData
from fleetctl_adapters.natnet.dispatch import PacketDecoder
from fleetctl_adapters.natnet.messages import ServerInfo, encode_sender
from fleetctl_adapters.natnet.modeldef import ModelDefinitions
from fleetctl_adapters.natnet.protocol import MAX_DATAGRAM, MessageId, packet

log = structlog.get_logger(__name__)

#: What we announce in NAT_CONNECT (sSender + sConnectionOptions, as PacketClient 4.x).
CLIENT_NAME = "fleetctl"
CLIENT_VERSION = (0, 1, 0, 0)
#: The newest NatNet this client decodes (the sSender's NatNet version field).
CLIENT_NATNET = (4, 2, 0, 0)
#: How often a request is re-sent while waiting for its reply, s.
RETRY_S = 0.25
#: Least interval between two model-definition requests, s.
MODELDEF_INTERVAL_S = 1.0


@dataclass(frozen=True)
class Endpoints:
    """Where to talk and listen (IPv4 dotted quads, UDP ports).

    local_address: the host's NIC that faces Motive: the command socket binds to
        it and the multicast membership is made on it ("0.0.0.0": any).
    multicast: join ``group``:``data_port``; otherwise unicast (keep-alives sent).
    """

    server: str
    command_port: int
    local_address: str
    multicast: bool
    group: str
    data_port: int
    receive_buffer: int
    keepalive_s: float


class NatNetClient:
    """Handshake on the calling thread, then receive on a thread of its own.

    :param on_frame: called on the receive thread with (frame, receive_ns).
    :param on_modeldef: called on the receive thread with new model definitions.
    :param now_ns: the host clock that stamps receive times.
    """

    def __init__(self, decoder: PacketDecoder, now_ns: Callable[[], int],
                 on_frame: Callable[[FrameOfData, int], None],
                 on_modeldef: Callable[[ModelDefinitions], None]) -> None:
        self.decoder = decoder
        self._now_ns = now_ns
        self._on_frame = on_frame
        self._on_modeldef = on_modeldef
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._modeldef_wanted = threading.Event()
        self._last_modeldef_request = -1e9
        self._endpoints: Endpoints | None = None
        self.socket_errors = 0
        self.callback_errors = 0
        self.datagrams = 0
        self.ignored = 0
        self.memberships: list[tuple[str, str]] = []

    # ------------------------------------------------------------ setup (caller's thread)

    def open_command(self, server: str, command_port: int, local_address: str,
                     receive_buffer: int) -> None:
        """Create the command socket (any local port on ``local_address``)."""
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            _set_rcvbuf(cmd, receive_buffer)
            cmd.bind((local_address, 0))
            cmd.setblocking(False)
        except OSError:
            cmd.close()
            raise
        self._cmd = cmd
        self._server = (server, command_port)

    def handshake(self, timeout_s: float) -> ServerInfo | None:
        """NAT_CONNECT until a valid NAT_SERVERINFO arrives; None if none in ``timeout_s``.

        The connection options ask for the latest bitstream (all zeros).
        """
        payload = encode_sender(CLIENT_NAME, CLIENT_VERSION, CLIENT_NATNET, bitstream=(0, 0, 0, 0))
        reply = self._request(packet(MessageId.CONNECT, payload), MessageId.SERVERINFO,
                              ServerInfo, timeout_s)
        return reply  # type: ignore[return-value]

    def fetch_model_definitions(self, timeout_s: float) -> ModelDefinitions | None:
        """NAT_REQUEST_MODELDEF until NAT_MODELDEF arrives (None if not in time)."""
        self._last_modeldef_request = time.monotonic()
        reply = self._request(packet(MessageId.REQUEST_MODELDEF), MessageId.MODELDEF,
                              ModelDefinitions, timeout_s)
        return reply  # type: ignore[return-value]

    def _request(self, request: bytes, msg_id: int, reply_type: type,
                 timeout_s: float) -> object | None:
        """Send ``request`` every RETRY_S until a valid ``reply_type`` (message ``msg_id``)
        comes back; anything else arriving meanwhile is dropped."""
        reply_id = struct.pack("<H", msg_id)
        if self._cmd is None:
            raise RuntimeError("open_command() first")
        deadline = time.monotonic() + timeout_s
        next_send = 0.0
        with selectors.DefaultSelector() as sel:
            sel.register(self._cmd, selectors.EVENT_READ)
            while (now := time.monotonic()) < deadline:
                if now >= next_send:
                    self._cmd.sendto(request, self._server)
                    next_send = now + RETRY_S
                if not sel.select(min(deadline, next_send) - now):
                    continue
                data = self._recv(self._cmd)
                if data is None or data[:2] != reply_id:
                    continue  # e.g. early unicast frames: not counted, not decoded
                msg = self.decoder.decode(data)
                if isinstance(msg, reply_type):
                    return msg
        return None

    def open_data(self, endpoints: Endpoints) -> None:
        """Join the multicast group (multicast mode); remember where to keep alive."""
        self._endpoints = endpoints
        if not endpoints.multicast:
            return
        data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if sys.platform != "linux" and hasattr(socket, "SO_REUSEPORT"):  # macOS/BSD need it
                data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            _set_rcvbuf(data, endpoints.receive_buffer)
            # Bind on any address: on Linux a socket bound to the NIC's own address
            # receives no multicast; the NIC goes only into the membership.
            data.bind(("", endpoints.data_port))
            mreq = socket.inet_aton(endpoints.group) + socket.inet_aton(endpoints.local_address)
            data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            data.setblocking(False)
        except OSError:
            data.close()
            raise
        self._data = data
        self.memberships.append((endpoints.group, endpoints.local_address))
        log.info("natnet multicast joined", group=endpoints.group, port=endpoints.data_port,
                 interface=endpoints.local_address)

    @property
    def data_port(self) -> int | None:
        """The bound multicast data port (None in unicast)."""
        return self._data.getsockname()[1] if self._data is not None else None

    # ------------------------------------------------------------ the receive thread

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="fleetctl-natnet-rx", daemon=True)
        self._thread.start()

    def request_model_definitions(self) -> None:
        """Ask (from any thread) for fresh model definitions; rate-limited."""
        self._modeldef_wanted.set()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        for sock in (self._cmd, self._data, self._wake_r):
            if sock is not None:
                sel.register(sock, selectors.EVENT_READ)
        keepalive = None if self._endpoints is None or self._endpoints.multicast else \
            self._endpoints.keepalive_s
        next_keepalive = 0.0
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if keepalive is not None and now >= next_keepalive:
                    self._send(packet(MessageId.KEEPALIVE))
                    next_keepalive = now + keepalive
                self._maybe_request_modeldef(now)
                timeout = 0.1 if keepalive is None else max(0.0, min(0.1, next_keepalive - now))
                for key, _ in sel.select(timeout):
                    if key.fileobj is self._wake_r:
                        return
                    self._drain(key.fileobj)  # type: ignore[arg-type]
        finally:
            sel.close()

    def _drain(self, sock: socket.socket) -> None:
        """Handle every datagram waiting on ``sock``, oldest first."""
        for _ in range(1024):  # bounded, so the other sockets get their turn
            data = self._recv(sock)
            if data is None:
                return
            receive_ns = self._now_ns()
            self.datagrams += 1
            msg = self.decoder.decode(data)
            try:
                if isinstance(msg, FrameOfData):
                    self._on_frame(msg, receive_ns)
                elif isinstance(msg, ModelDefinitions):
                    self._on_modeldef(msg)
                elif msg is not None:
                    self.ignored += 1
            except Exception as exc:  # a consumer bug must not stop reception
                self.callback_errors += 1
                log.warning("natnet frame handler failed", error=repr(exc))

    def _maybe_request_modeldef(self, now: float) -> None:
        if self._modeldef_wanted.is_set() and now - self._last_modeldef_request >= MODELDEF_INTERVAL_S:
            self._modeldef_wanted.clear()
            self._last_modeldef_request = now
            self._send(packet(MessageId.REQUEST_MODELDEF))

    def _recv(self, sock: socket.socket) -> bytes | None:
        try:
            return sock.recv(MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:  # e.g. ICMP unreachable reported on the socket
            self.socket_errors += 1
            log.debug("natnet receive error", error=str(exc))
            return None

    def _send(self, data: bytes) -> None:
        if self._cmd is None:
            return
        try:
            self._cmd.sendto(data, self._server)
        except OSError as exc:
            self.socket_errors += 1
            log.debug("natnet send error", error=str(exc))

    # ------------------------------------------------------------ shutdown

    def close(self) -> None:
        """Stop the thread, say goodbye in unicast, close every socket."""
        self._stop.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._endpoints is not None and not self._endpoints.multicast:
            self._send(packet(MessageId.DISCONNECT))
        for sock in (self._data, self._cmd, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        self._data = self._cmd = None


def _set_rcvbuf(sock: socket.socket, size: int) -> None:
    """Ask for a large kernel buffer: a lost fragment loses a whole big frame."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    except OSError as exc:
        log.debug("natnet SO_RCVBUF refused", size=size, error=str(exc))
