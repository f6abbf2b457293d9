"""Simulated robots driven as their real links drive the real ones.

A link's description (:class:`fleetctl.interfaces.LinkDescription`) says what it does to
a command: it writes a new setpoint at most ``command_rate_hz`` times a second (the newest
wins), carries it in steps of ``resolution``, and its robot follows it through its own
``motion`` (an AmigoBot ramps its wheels at its accelerations, decelerating differently).
:func:`modelled_links` wraps the simulated links with that, so the preflight and ``replay
--compare-sim`` predict what the lab's robots do rather than what ideal ones do. The model
is the adapter's own: the core only reads the description.
"""

from __future__ import annotations

from collections.abc import Mapping

from fleetctl.clock import Clock
from fleetctl.interfaces import ESTOP, LinkDescription, RobotLink
from fleetctl.types import RobotStatus


class ModelledLink:
    """A robot link (the simulated one) behind what ``description`` says a link does.
    ``clock`` gives the time of each send (the loop's simulated clock)."""

    def __init__(self, link: RobotLink, description: LinkDescription, clock: Clock):
        self.link, self.description, self.clock = link, description, clock
        self.robot_id = link.robot_id
        # not a member of the simulated links' fleet: the loop drives it robot by robot
        self.capabilities = link.capabilities & {ESTOP}
        rate = description.command_rate_hz
        self._period_ns = round(1e9 / rate) if rate else 0
        self._setpoint = (0.0, 0.0)  # what the robot was last told, in the link's resolution
        self._drive = (0.0, 0.0)  # what it drives now, after its motion model
        self._next_write_ns = 0
        self._last_ns: int | None = None

    def connect(self) -> None:
        self.link.connect()

    def send(self, v: float, w: float) -> None:
        now = self.clock.now_ns()
        if now >= self._next_write_ns:
            self._setpoint = self._carried(v, w)
            self._next_write_ns = now + self._period_ns
        dt = 0.0 if self._last_ns is None else (now - self._last_ns) * 1e-9
        self._last_ns = now
        motion = self.description.motion
        self._drive = self._setpoint if motion is None else motion.follow(self._drive, self._setpoint, dt)
        self.link.send(*self._drive)

    def _carried(self, v: float, w: float) -> tuple[float, float]:
        """(v, w) in the link's resolution: the nearest whole steps."""
        if self.description.resolution is None:
            return v, w
        dv, dw = self.description.resolution
        return round(v / dv) * dv, round(w / dw) * dw

    def stop(self) -> None:
        self._setpoint = self._drive = (0.0, 0.0)
        self.link.stop()

    def estop(self) -> None:
        self._setpoint = self._drive = (0.0, 0.0)
        self.link.estop()

    def status(self) -> RobotStatus:
        return self.link.status()

    def describe(self) -> LinkDescription:
        return self.description

    def close(self) -> None:
        self.link.close()


def modelled_links(links: Mapping[str, RobotLink], descriptions: Mapping[str, LinkDescription],
                   clock: Clock) -> dict[str, RobotLink]:
    """``links`` driven as ``descriptions`` say; a link whose description changes nothing
    is left as it is."""
    return {rid: ModelledLink(link, descriptions[rid], clock) if descriptions[rid].changes_commands else link
            for rid, link in links.items()}
