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
_KIND_NAMES = {FrameOfData: "frame", ServerInfo: "server_info", ModelDefinitions: "model_definitions",
               Response: "response", EchoResponse: "echo_response", Other: "other"}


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


#: One version per distinct frame layout (natnet.md §3.6), with the range it stands for:
#: what a frame that the negotiated version cannot read is tried against.
PROBE_VERSIONS: tuple[tuple[Version, str], ...] = (
    (Version(2, 0), "2.0"), (Version(2, 1), "2.1-2.2"), (Version(2, 3), "2.3-2.5"),
    (Version(2, 6), "2.6"), (Version(2, 7), "2.7-2.8"), (Version(2, 9), "2.9-2.10"),
    (Version(2, 11), "2.11"), (Version(3, 0), "3.0-4.0"), (Version(4, 1), "4.1-4.x"),
)
#: Probe the first frames that fail, then one in PROBE_EVERY (probing costs ~9 decodes).
PROBE_FIRST, PROBE_EVERY = 32, 64


class PacketDecoder:
    """Decodes datagrams for one server, counting the bad ones by kind.

    ``errors`` has one fixed key per kind, so memory stays bounded whatever arrives.
    ``decoded`` counts the good ones by message (frame, model_definitions,
    server_info, response, echo_response, other). ``versions_advertised`` holds the
    NatNet versions of every NAT_SERVERINFO decoded; ``versions_seen`` counts, for
    frames the negotiated version could not read, which layouts do read them
    exactly ("none" if no known layout does).
    """

    def __init__(self, version: tuple[int, ...] | None = None) -> None:
        self.errors: Counter[str] = Counter({k: 0 for k in ERROR_KINDS})
        self.last_error = ""
        self.datagrams = 0
        self.decoded: Counter[str] = Counter()
        self.versions_advertised: list[str] = []
        self.versions_seen: Counter[str] = Counter()
        self.frame_failures = 0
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
        self.datagrams += 1
        try:
            if self._layout is not None and datagram[:2] == b"\x07\x00":
                msg: Message = decode_frame(datagram, self._layout)  # the hot path
                self.decoded["frame"] += 1
                return msg
            msg = decode_packet(datagram, self._version)
        except DecodeError as exc:
            self._count(exc.kind, str(exc))
            self._probe(datagram)
            return None
        except Exception as exc:  # a decoder bug must not kill the receive thread
            self._count("garbage", f"{type(exc).__name__}: {exc}")
            log.warning("natnet decoder failed", error=repr(exc))
            return None
        self.decoded[_KIND_NAMES.get(type(msg), "other")] += 1
        if isinstance(msg, ServerInfo):
            advertised = str(msg.natnet_version)
            if advertised not in self.versions_advertised and len(self.versions_advertised) < 8:
                self.versions_advertised.append(advertised)
        return msg

    def _probe(self, datagram: bytes) -> None:
        """Which known layouts read a frame that the negotiated one did not."""
        if datagram[:2] != b"\x07\x00":
            return
        self.frame_failures += 1
        n = self.frame_failures
        if n > PROBE_FIRST and n % PROBE_EVERY:
            return
        fits = []
        for version, label in PROBE_VERSIONS:
            try:
                decode_frame(datagram, version)
            except Exception:  # any failure just means "not this layout"
                continue
            fits.append(label)
        for label in fits or ["none"]:
            self.versions_seen[label] += 1

    def _count(self, kind: str, message: str) -> None:
        self.errors[kind] += 1
        self.last_error = message[:200]
