"""A simulated robot link that drives its robot as the ARIA link drives an AmigoBot.

The loop's commands reach a real AmigoBot changed in four ways the ideal simulation
ignores: the link writes a new setpoint at most ``command_rate_hz`` times a second (the
newest wins), the protocol carries whole mm/s and whole deg/s, and the robot's firmware
ramps its wheels at its accelerations (accelerating and decelerating differently).
:func:`aria_like` wraps the simulated links with that, so the preflight and
``replay --compare-sim`` predict what the lab's robots do rather than what ideal ones do.
Defaults are the AmigoBot's (MobileSim's amigo model, as tools/amigobot_emulator.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: AmigoBot drive dynamics (m/s², rad/s²): accelerating, decelerating.
ACCEL, DECEL = 0.3, 0.75
ROT_ACCEL, ROT_DECEL = 0.87, 2.5


@dataclass
class AriaModel:
    """What the link and the firmware do to a command: rate, resolution, ramps."""

    command_rate_hz: float = 10.0
    accel: float = ACCEL
    decel: float = DECEL
    rot_accel: float = ROT_ACCEL
    rot_decel: float = ROT_DECEL

    @classmethod
    def of(cls, fleet) -> AriaModel | None:
        """The model of ``fleet``'s robots if they are driven over ARIA (None: they are not)."""
        if fleet.robot_link.kind != "aria":
            return None
        s = fleet.robot_link.settings
        return cls(command_rate_hz=float(s.get("command_rate_hz", 10.0)),
                   accel=float(s.get("trans_accel") or ACCEL), rot_accel=float(s.get("rot_accel") or ROT_ACCEL))


def _ramp(current: float, target: float, up: float, down: float, dt: float) -> float:
    """One step of a firmware ramp: towards ``target`` at ``up`` when speeding up, ``down``
    when slowing down (or reversing through zero)."""
    rate = up if abs(target) > abs(current) and current * target >= 0 else down
    step = rate * dt
    return target if abs(target - current) <= step else current + math.copysign(step, target - current)


class AriaModelLink:
    """A robot link (the simulated one) behind an ARIA-like link: see :class:`AriaModel`.
    ``clock`` gives the time of each send (the loop's simulated clock)."""

    def __init__(self, link, model: AriaModel, clock):
        self.link, self.model, self.clock = link, model, clock
        self.capabilities = link.capabilities
        self._setpoint = (0.0, 0.0)  # what the robot was last told, protocol-rounded
        self._wheels = (0.0, 0.0)  # what it drives now, after the ramps
        self._next_write_ns = 0
        self._last_ns: int | None = None

    def __getattr__(self, name):  # status(), close(), robot_id, ... are the wrapped link's
        return getattr(self.link, name)

    def connect(self) -> None:
        self.link.connect()

    def send(self, v: float, w: float) -> None:
        now = self.clock.now_ns()
        if now >= self._next_write_ns:
            # whole mm/s and whole deg/s, as VEL and RVEL carry them
            self._setpoint = (round(v * 1000.0) / 1000.0, math.radians(round(math.degrees(w))))
            self._next_write_ns = now + round(1e9 / self.model.command_rate_hz)
        dt = 0.0 if self._last_ns is None else (now - self._last_ns) * 1e-9
        self._last_ns = now
        m = self.model
        self._wheels = (_ramp(self._wheels[0], self._setpoint[0], m.accel, m.decel, dt),
                        _ramp(self._wheels[1], self._setpoint[1], m.rot_accel, m.rot_decel, dt))
        self.link.send(*self._wheels)

    def stop(self) -> None:
        self._setpoint = self._wheels = (0.0, 0.0)
        self.link.stop()

    def estop(self) -> None:
        self._setpoint = self._wheels = (0.0, 0.0)
        self.link.estop()


def aria_like(fleet, links: dict, clock) -> dict:
    """``links`` wrapped as ARIA drives AmigoBots, if ``fleet`` uses the ARIA link."""
    model = AriaModel.of(fleet)
    if model is None:
        return links
    return {rid: AriaModelLink(link, model, clock) for rid, link in links.items()}
