"""ARIA robot link: drives MobileRobots AmigoBots (``amigo``, ``amigo-sh``) over the
ARIA client-server protocol, through any pyserial URL (serial port or ``socket://``).

Registered as the ``aria`` robot link. The packet API (framing, checksum, receiver,
SIP decoding) and the AmigoBot's drive (:class:`Dynamics`, the one model of its motion)
are exported too, for tools and tests.
"""

from fleetctl_adapters.aria.link import AriaRobotLink
from fleetctl_adapters.aria.model import DYNAMICS, Dynamics
from fleetctl_adapters.aria.odometry import OdometryTracker
from fleetctl_adapters.aria.packet import (
    Command,
    PacketType,
    checksum,
    command,
    decode_command,
    decode_vel2,
    frame,
    plausible_server_frame,
    vel2,
    vel2_word,
    verify,
)
from fleetctl_adapters.aria.receiver import PacketReceiver, ReceiverStats
from fleetctl_adapters.aria.refusal import CommandRefused, LinkCounters
from fleetctl_adapters.aria.settings import AriaSettings
from fleetctl_adapters.aria.sip import (
    Identity,
    RobotConfig,
    Sip,
    parse_config,
    parse_sip,
    parse_sync2,
)
from fleetctl_adapters.aria.units import AMIGO, AMIGO_SH, RobotModel, model_for_subclass

__all__ = [
    "AMIGO",
    "AMIGO_SH",
    "DYNAMICS",
    "AriaRobotLink",
    "AriaSettings",
    "Command",
    "CommandRefused",
    "Dynamics",
    "Identity",
    "LinkCounters",
    "OdometryTracker",
    "PacketReceiver",
    "PacketType",
    "ReceiverStats",
    "RobotConfig",
    "RobotModel",
    "Sip",
    "checksum",
    "command",
    "decode_command",
    "decode_vel2",
    "frame",
    "model_for_subclass",
    "parse_config",
    "parse_sip",
    "parse_sync2",
    "plausible_server_frame",
    "verify",
    "vel2",
    "vel2_word",
]
