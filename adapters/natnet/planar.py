"""The one place where a Motive pose becomes a planar control-frame pose
(natnet.md §3.8; design.md "Conventions").

Motive's world is right-handed and Y-up by default (Z-up is a streaming option).
The control frame is right-handed Z-up on the floor: x, y in metres, θ in radians
counter-clockwise from +x.

- Y-up stream: a +90° rotation about X, ``(x, y, z) -> (x, -z, y)``.
- Z-up stream: the identity.

The heading is that of the robot's forward axis, a local axis of the rigid body
(``+x`` when the body was created with its x along the robot's nose), rotated
into the world by the body's quaternion and projected on the floor. With forward
``+x`` this gives the sheet's formulas:

- Y-up: ``θ = atan2(2(qw·qy − qx·qz), 1 − 2(qy² + qz²))``
- Z-up: ``θ = atan2(2(qw·qz + qx·qy), 1 − 2(qy² + qz²))``
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

UpAxis = Literal["y", "z"]
ForwardAxis = Literal["+x", "-x", "+y", "-y", "+z", "-z"]

#: A forward axis whose floor projection is shorter than this (the body tilted more
#: than about 84°) gives no usable heading.
MIN_FLOOR_PROJECTION = 0.1


@dataclass(frozen=True)
class PlanarMapping:
    """Maps (position m, quaternion qx qy qz qw) in Motive's world to (x m, y m, θ rad).

    up_axis: Motive's up axis, "y" (default) or "z".
    forward_axis: the body's local axis along the robot's forward direction; it
        must be horizontal, so not the up axis.
    """

    up_axis: UpAxis = "y"
    forward_axis: ForwardAxis = "+x"

    def __post_init__(self) -> None:
        if self.up_axis not in ("y", "z"):
            raise ValueError(f"up_axis must be 'y' or 'z', not {self.up_axis!r}")
        if self.forward_axis not in ("+x", "-x", "+y", "-y", "+z", "-z"):
            raise ValueError(f"forward_axis must be ±x, ±y or ±z, not {self.forward_axis!r}")
        if self.forward_axis[1] == self.up_axis:
            raise ValueError(f"forward axis {self.forward_axis} is the up axis")

    def __call__(self, position: tuple[float, float, float],
                 orientation: tuple[float, float, float, float]) -> tuple[float, float, float] | None:
        """(x, y, θ) in the control frame, or None when the heading is undefined."""
        px, py, pz = position
        fx, fy, fz = _rotate_axis(orientation, self.forward_axis)
        if self.up_axis == "y":
            x, y, hx, hy = px, -pz, fx, -fz
        else:
            x, y, hx, hy = px, py, fx, fy
        if math.hypot(hx, hy) < MIN_FLOOR_PROJECTION:
            return None
        return x, y, math.atan2(hy, hx)


def _rotate_axis(q: tuple[float, float, float, float], axis: str) -> tuple[float, float, float]:
    """The body's local ``axis`` in the world: a column of the rotation matrix of q."""
    qx, qy, qz, qw = q
    n = qx * qx + qy * qy + qz * qz + qw * qw
    s = 2.0 / n if n > 0.0 else 0.0  # normalises a slightly non-unit quaternion
    letter, sign = axis[1], (1.0 if axis[0] == "+" else -1.0)
    if letter == "x":
        col = (1 - s * (qy * qy + qz * qz), s * (qx * qy + qw * qz), s * (qx * qz - qw * qy))
    elif letter == "y":
        col = (s * (qx * qy - qw * qz), 1 - s * (qx * qx + qz * qz), s * (qy * qz + qw * qx))
    else:
        col = (s * (qx * qz + qw * qy), s * (qy * qz - qw * qx), 1 - s * (qx * qx + qy * qy))
    return sign * col[0], sign * col[1], sign * col[2]
