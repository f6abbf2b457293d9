"""Link-wide settings of the ARIA driver (the fleet file's ``robot_link.settings``)."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


#: The default command timeout in periods of the slower of the loop and the link: a robot
#: never sees setpoints faster than the link writes them, so fewer would stop it on noise.
COMMAND_TIMEOUT_PERIODS = 3
#: ... and at most this, s, whatever the rates: well inside the robot's 2 s watchdog.
COMMAND_TIMEOUT_MAX_S = 1.0


class AriaSettings(BaseModel):
    """Settings shared by every AmigoBot of a fleet. SI units unless a name says otherwise."""

    model_config = ConfigDict(extra="forbid")

    baud: int = Field(
        9600,
        gt=0,
        description="Serial rate, bit/s (AmigoBot default 9600). Ignored by TCP transports but "
        "always used for the byte budget, since a wireless bridge still talks 9600 to the robot.",
    )
    command_rate_hz: float = Field(
        10.0, gt=0, le=1000, description="Highest rate, Hz, at which new setpoints are written."
    )
    keepalive_s: float = Field(
        0.5,
        gt=0,
        description="Setpoints are re-sent after this many s without a write, well inside the "
        "robot's 2 s watchdog (ARIA re-sends every 0.5 s); tightened to a third of the watchdog "
        "a robot reports in its CONFIGpac.",
    )
    link_utilization: float = Field(
        0.75,
        gt=0,
        le=1,
        description="Fraction of the raw byte rate (baud/10 bytes/s) the driver plans for, "
        "shared with the SIPs; the rest is margin.",
    )
    command_timeout_s: float | None = Field(
        None,
        gt=0,
        lt=2.0,
        description="A robot whose last send is older than this, s, is stopped (VEL 0, RVEL 0) "
        "and counted in command_timeouts, so a stalled loop never leaves it driving on its last "
        "setpoint under the keep-alives; None: three periods of the slower of the fleet's rate_hz "
        "and command_rate_hz, at most 1 s. Below the robot's 2 s watchdog, the last resort.",
    )
    sip_timeout_s: float = Field(
        1.0, gt=0, description="A link with no SIP for this long, s, is reported lost."
    )
    connect_timeout_s: float = Field(
        10.0, gt=0, description="Upper bound, s, on one connection attempt (open, sync, bring-up)."
    )
    sync_timeout_s: float = Field(
        1.0, gt=0, description="Wait, s, for the echo of each SYNC step (ARIA: 1 s)."
    )
    sync_attempts: int = Field(
        50, ge=3, description="SYNC packets sent before giving up on one connection attempt."
    )
    config_timeout_s: float = Field(
        1.0,
        ge=0,
        description="Wait, s, for the CONFIGpac with the robot's speed limits; 0 skips CONFIG.",
    )
    reconnect: bool = Field(True, description="Reconnect in the background after a lost link.")
    reconnect_backoff_s: float = Field(
        0.5, gt=0, description="First wait, s, before reconnecting; doubles per failed attempt."
    )
    reconnect_backoff_max_s: float = Field(8.0, gt=0, description="Longest reconnect wait, s.")
    write_timeout_s: float = Field(
        0.5, gt=0, description="A write that cannot complete in this many s fails the link."
    )
    close_timeout_s: float = Field(
        2.0, gt=0, description="Bound, s, on close(): waiting for the I/O thread to finish."
    )
    model: Literal["auto", "amigo", "amigo-sh"] = Field(
        "auto",
        description="Unit factors to use: 'auto' follows the SYNC2 subclass; a model name "
        "overrides it (and allows robots that report an unknown subclass).",
    )
    sonar: bool = Field(
        False, description="Keep the sonar on (off saves SIP bytes and the clicking)."
    )
    reset_odometry: bool = Field(
        True, description="Send SETO at connect so odometry starts at (0, 0, 0)."
    )
    trans_accel: float | None = Field(
        None, gt=0, description="Translational acceleration, m/s² (SETA); None keeps the robot's."
    )
    trans_decel: float | None = Field(
        None, gt=0, description="Translational deceleration, m/s² (SETA -); None keeps the robot's."
    )
    rot_accel: float | None = Field(
        None, gt=0, description="Rotational acceleration, rad/s² (SETRA); None keeps the robot's."
    )
    rot_decel: float | None = Field(
        None, gt=0, description="Rotational deceleration, rad/s² (SETRA -); None keeps the robot's."
    )

    def command_timeout(self, rate_hz: float | None) -> float:
        """The command timeout, s, for a loop at ``rate_hz`` (None: not known)."""
        if self.command_timeout_s is not None:
            return self.command_timeout_s
        slowest = min(self.command_rate_hz, rate_hz or math.inf)
        return min(COMMAND_TIMEOUT_PERIODS / slowest, COMMAND_TIMEOUT_MAX_S)

    @model_validator(mode="after")
    def _check(self) -> AriaSettings:
        if self.reconnect_backoff_max_s < self.reconnect_backoff_s:
            raise ValueError("reconnect_backoff_max_s must be >= reconnect_backoff_s")
        if self.keepalive_s >= 2.0:
            raise ValueError("keepalive_s must stay well inside the robot's 2 s watchdog")
        return self
