"""NatNet (OptiTrack Motive) pose source for fleetctl, and its decoder.

    NatNetPoseSource        the pose source (entry point ``natnet``)
    decode_frame            NAT_FRAMEOFDATA -> FrameOfData (NatNet 2.0-4.x)
    decode_model_definitions, decode_server_info, decode_packet, PacketDecoder
    PlanarMapping           Motive pose -> control-frame (x, y, theta)
    ClockSync               server clock -> host monotonic clock

See README.md beside this file for the settings and lab setup.
"""

from fleetctl_adapters.natnet.bodies import RigidBody, RigidBodyMarker
from fleetctl_adapters.natnet.clock_sync import ClockSync, ticks_to_ns
from fleetctl_adapters.natnet.decode import FrameOfData, decode_frame
from fleetctl_adapters.natnet.dispatch import Message, PacketDecoder, decode_packet
from fleetctl_adapters.natnet.messages import (
    EchoResponse,
    Other,
    Response,
    Sender,
    ServerInfo,
    decode_echo_request,
    decode_echo_response,
    decode_sender,
    decode_server_info,
)
from fleetctl_adapters.natnet.modeldef import (
    ModelDefinitions,
    RigidBodyDescription,
    decode_model_definitions,
)
from fleetctl_adapters.natnet.planar import PlanarMapping
from fleetctl_adapters.natnet.protocol import (
    ERROR_KINDS,
    DecodeError,
    MessageId,
    Version,
    split_header,
)
from fleetctl_adapters.natnet.sequence import FrameSequence
from fleetctl_adapters.natnet.settings import NatNetSettings
from fleetctl_adapters.natnet.source import NatNetPoseSource

__all__ = [
    "ERROR_KINDS",
    "ClockSync",
    "DecodeError",
    "EchoResponse",
    "FrameOfData",
    "FrameSequence",
    "Message",
    "MessageId",
    "ModelDefinitions",
    "NatNetPoseSource",
    "NatNetSettings",
    "Other",
    "PacketDecoder",
    "PlanarMapping",
    "Response",
    "RigidBody",
    "RigidBodyDescription",
    "RigidBodyMarker",
    "Sender",
    "ServerInfo",
    "Version",
    "decode_echo_request",
    "decode_echo_response",
    "decode_frame",
    "decode_model_definitions",
    "decode_packet",
    "decode_sender",
    "decode_server_info",
    "split_header",
    "ticks_to_ns",
]
