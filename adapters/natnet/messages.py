"""The small command-channel messages (natnet.md §1.2, §2): server info, the
client's sSender, responses and echoes.
"""

from __future__ import annotations

import socket
import struct
from typing import NamedTuple

from fleetctl_adapters.natnet.protocol import (
    DecodeError,
    MessageId,
    Version,
    split_header,
)

_SENDER = struct.Struct("<256s4B4B")  # name, app version, NatNet version (264 bytes)
_CONNECTION = struct.Struct("<QHB4s")  # clock Hz, data port, multicast, group (15 bytes)
_U64X2 = struct.Struct("<QQ")
_U64 = struct.Struct("<Q")


class ServerInfo(NamedTuple):
    """NAT_SERVERINFO. The last four fields exist from NatNet 3.0 on (else None).

    clock_frequency: Hz of the server's high-resolution tick clock.
    multicast_group: dotted quad, e.g. "239.255.42.99".
    """

    app_name: str
    app_version: tuple[int, int, int, int]
    natnet_version: Version
    clock_frequency: int | None = None
    data_port: int | None = None
    is_multicast: bool | None = None
    multicast_group: str | None = None


class Sender(NamedTuple):
    """An sSender (NAT_CONNECT, NAT_DISCOVERY); ``bitstream`` is the 4.x
    sConnectionOptions request (all zeros = latest), None if absent."""

    name: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    subscribed_only: bool | None = None
    bitstream: tuple[int, int, int, int] | None = None


class Response(NamedTuple):
    """NAT_RESPONSE: a 4-byte value or a NUL-terminated string."""

    payload: bytes

    @property
    def text(self) -> str | None:
        """The string answer, or None for a 4-byte value."""
        if len(self.payload) == 4:
            return None
        return self.payload.split(b"\0", 1)[0].decode("utf-8", "replace")


class EchoResponse(NamedTuple):
    """NAT_ECHORESPONSE: the client's echoed time, the server's ticks at receipt."""

    echoed: int
    server_ticks: int


class Other(NamedTuple):
    """Any other well-formed message (kept as its id and payload)."""

    msg_id: int
    payload: bytes


def _cut(raw: bytes) -> str:
    """A fixed char[] field: the bytes after the first NUL are uninitialised memory."""
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


def decode_server_info(datagram: bytes) -> ServerInfo:
    """Decode NAT_SERVERINFO, deciding by the payload length (264 or 279 bytes).

    :raises DecodeError: truncated (payload < 264), or not a server info.
    """
    msg_id, size = split_header(datagram)
    if msg_id != MessageId.SERVERINFO:
        raise DecodeError("garbage", f"message id {msg_id} is not a server info")
    if size < _SENDER.size:
        raise DecodeError("truncated", f"server info of {size} B, at least 264 expected")
    name, *v = _SENDER.unpack_from(datagram, 4)
    base = ServerInfo(_cut(name), tuple(v[:4]), Version(*v[4:]))
    if size < _SENDER.size + _CONNECTION.size:  # before NatNet 3.0
        return base
    freq, port, multicast, group = _CONNECTION.unpack_from(datagram, 4 + _SENDER.size)
    return base._replace(
        clock_frequency=freq, data_port=port, is_multicast=bool(multicast),
        multicast_group=socket.inet_ntoa(group),
    )


def decode_sender(datagram: bytes) -> Sender:
    """Decode NAT_CONNECT / NAT_DISCOVERY when it carries an sSender."""
    _, size = split_header(datagram)
    if size < _SENDER.size:
        raise DecodeError("truncated", f"sSender of {size} B, 264 expected")
    name, *v = _SENDER.unpack_from(datagram, 4)
    sender = Sender(_cut(name), tuple(v[:4]), tuple(v[4:]))
    if size >= _SENDER.size + 5:
        sub, *bits = struct.unpack_from("<B4B", datagram, 4 + _SENDER.size)
        sender = sender._replace(subscribed_only=bool(sub), bitstream=tuple(bits))
    return sender


def encode_sender(name: str, app_version: tuple[int, ...], natnet_version: tuple[int, ...],
                  bitstream: tuple[int, ...] | None = None) -> bytes:
    """An sSender payload (264 B), plus sConnectionOptions when ``bitstream`` is given."""
    payload = _SENDER.pack(name.encode()[:255], *_four(app_version), *_four(natnet_version))
    if bitstream is not None:
        payload += struct.pack("<B4B", 0, *_four(bitstream))
    return payload


def _four(version: tuple[int, ...]) -> tuple[int, int, int, int]:
    return (tuple(version) + (0, 0, 0, 0))[:4]  # type: ignore[return-value]


def decode_echo_request(datagram: bytes) -> int:
    """NAT_ECHOREQUEST: the client's uint64 time."""
    _, size = split_header(datagram)
    if size < 8:
        raise DecodeError("truncated", f"echo request of {size} B")
    return _U64.unpack_from(datagram, 4)[0]


def decode_echo_response(datagram: bytes) -> EchoResponse:
    _, size = split_header(datagram)
    if size < 16:
        raise DecodeError("truncated", f"echo response of {size} B")
    return EchoResponse(*_U64X2.unpack_from(datagram, 4))
