"""One entry point for any received datagram: decode it by message id, or count
it as bad by kind. Nothing raises out of :meth:`PacketDecoder.decode`.
"""

from __future__ import annotations

from collections import Counter
from typing import Union

import structlog

from fleetctl_adapters.natnet.decode import FrameOfData, decode_frame
from fleetctl_adapters.natnet.layout import Layout, layout_for
from fleetctl_adapters.natnet.messages import (
    EchoResponse,
    Other,
    Response,
    ServerInfo,
    decode_echo_response,
    decode_server_info,
)
from fleetctl_adapters.natnet.modeldef import ModelDefinitions, decode_model_definitions
from fleetctl_adapters.natnet.protocol import (
    ERROR_KINDS,
    DecodeError,
    MessageId,
    Version,
    split_header,
)

log = structlog.get_logger(__name__)

Message = Union[FrameOfData, ServerInfo, ModelDefinitions, Response, EchoResponse, Other]


def decode_packet(datagram: bytes, version: tuple[int, ...] | None) -> Message:
    """Decode any NatNet datagram; frames and model definitions need ``version``.

    :raises DecodeError: on a bad datagram (see :data:`ERROR_KINDS`).
    """
    msg_id, _ = split_header(datagram)
    if msg_id == MessageId.FRAMEOFDATA or msg_id == MessageId.MODELDEF:
        if version is None:
            raise DecodeError("wrong_version", "no NatNet version known yet")
        if msg_id == MessageId.FRAMEOFDATA:
            return decode_frame(datagram, version)
        return decode_model_definitions(datagram, version)
    if msg_id == MessageId.SERVERINFO:
        return decode_server_info(datagram)
    if msg_id == MessageId.RESPONSE:
        return Response(bytes(datagram[4:]))
    if msg_id == MessageId.ECHORESPONSE:
        return decode_echo_response(datagram)
    return Other(msg_id, bytes(datagram[4:]))


class PacketDecoder:
    """Decodes datagrams for one server, counting the bad ones by kind.

    ``errors`` has one fixed key per kind, so memory stays bounded whatever arrives.
    """

    def __init__(self, version: tuple[int, ...] | None = None) -> None:
        self.errors: Counter[str] = Counter({k: 0 for k in ERROR_KINDS})
        self.last_error = ""
        self._version: Version | None = None
        self._layout: Layout | None = None
        if version is not None:
            self.version = Version.parse(version)

    @property
    def version(self) -> Version | None:
        return self._version

    @version.setter
    def version(self, value: Version) -> None:
        self._layout = layout_for(value)  # raises for an unsupported version
        self._version = value

    def decode(self, datagram: bytes) -> Message | None:
        """The decoded message, or None after counting a bad datagram."""
        try:
            if self._layout is not None and datagram[:2] == b"\x07\x00":
                return decode_frame(datagram, self._layout)  # the hot path
            return decode_packet(datagram, self._version)
        except DecodeError as exc:
            self._count(exc.kind, str(exc))
        except Exception as exc:  # a decoder bug must not kill the receive thread
            self._count("garbage", f"{type(exc).__name__}: {exc}")
            log.warning("natnet decoder failed", error=repr(exc))
        return None

    def _count(self, kind: str, message: str) -> None:
        self.errors[kind] += 1
        self.last_error = message[:200]
