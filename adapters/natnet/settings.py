"""The NatNet pose source's settings: ``pose_source.settings`` in the fleet file."""

from __future__ import annotations

import ipaddress
from typing import Literal

from fleetctl_adapters.natnet.planar import PlanarMapping
from fleetctl_adapters.natnet.protocol import (
    DEFAULT_COMMAND_PORT,
    Version,
    supported,
)
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PositiveFloat,
    field_validator,
    model_validator,
)

Port = int


class NatNetSettings(BaseModel):
    """How to reach Motive and how to read its poses. Addresses are IPv4 dotted quads."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    server: str = Field("127.0.0.1", description="Motive PC's address (its command port).")
    command_port: Port = Field(DEFAULT_COMMAND_PORT, ge=1, le=65535,
                               description="Motive's command UDP port (1510).")
    local_address: str = Field(
        "0.0.0.0",
        description="This host's address on the NIC that faces Motive: the command socket binds "
        "to it and the multicast group is joined on it. 0.0.0.0 = any (avoid with several NICs).",
    )
    multicast: bool | None = Field(
        None,
        description="true: join the multicast group; false: unicast (frames come to the command "
        "socket; keep-alives are sent); null: as the server reports (multicast if it cannot say).",
    )
    multicast_group: str | None = Field(
        None, description="Multicast group; null: the server's (NatNet 3.0+), else 239.255.42.99.")
    data_port: Port | None = Field(
        None, ge=0, le=65535,
        description="Multicast data UDP port; null: the server's (NatNet 3.0+), else 1511.")
    handshake: bool = Field(
        True, description="Ask the server (NAT_CONNECT) for its version, clock and multicast "
        "settings, and for the model definitions (rigid-body names).")
    natnet_version: str | None = Field(
        None, description="NatNet version, e.g. '3.0' or '4.1', used only when the server is not "
        "asked or does not answer the handshake.")
    clock_frequency_hz: int | None = Field(
        None, gt=0, description="Server tick frequency, Hz (NatNet 3.0+), used with natnet_version "
        "when the server is not asked.")
    connect_timeout_s: PositiveFloat = Field(
        2.0, description="How long start() waits for each handshake reply, s.")
    up_axis: Literal["y", "z"] = Field("y", description="Motive's up axis (Y-up is its default).")
    forward_axis: Literal["+x", "-x", "+y", "-y", "+z", "-z"] = Field(
        "+x", description="The rigid body's local axis that points along the robot's forward "
        "direction; must be horizontal (not the up axis).")
    stale_timeout_s: PositiveFloat = Field(
        0.5, description="No frame for this long makes the stream stale (status()), s.")
    keepalive_interval_s: PositiveFloat = Field(
        1.0, description="Unicast: interval between NAT_KEEPALIVE messages, s.")
    clock_window_s: PositiveFloat = Field(
        5.0, description="Sliding window of the server-to-host clock offset's minimum, s.")
    receive_buffer_bytes: int = Field(
        1 << 20, ge=65536, description="Requested SO_RCVBUF of each socket, bytes.")

    @field_validator("server", "local_address", "multicast_group")
    @classmethod
    def _ipv4(cls, value: str | None) -> str | None:
        if value is not None:
            ipaddress.IPv4Address(value)  # raises ValueError with a clear message
        return value

    @field_validator("multicast_group")
    @classmethod
    def _multicast(cls, value: str | None) -> str | None:
        if value is not None and not ipaddress.IPv4Address(value).is_multicast:
            raise ValueError(f"{value} is not a multicast address (224.0.0.0/4)")
        return value

    @field_validator("natnet_version")
    @classmethod
    def _version(cls, value: str | None) -> str | None:
        if value is not None and not supported(Version.parse(value)):
            raise ValueError(f"NatNet {value} is not supported (2.0 to 4.x)")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> NatNetSettings:
        PlanarMapping(self.up_axis, self.forward_axis)  # forward must not be the up axis
        if not self.handshake:
            if self.natnet_version is None:
                raise ValueError("handshake: false needs natnet_version")
            if self.multicast is False:
                raise ValueError("unicast needs the handshake (Motive learns the client from it)")
            if Version.parse(self.natnet_version) >= (3, 0) and self.clock_frequency_hz is None:
                raise ValueError("handshake: false with NatNet 3.0+ needs clock_frequency_hz")
        return self

    @property
    def version_override(self) -> Version | None:
        return Version.parse(self.natnet_version) if self.natnet_version else None
