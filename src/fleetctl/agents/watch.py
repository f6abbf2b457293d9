"""``fleetctl watch``: a live terminal view of a run, central or distributed.

It listens to ``<prefix>/state`` (a central run's FleetState), ``<prefix>/agent/*``
(each agent's message, binary: its row of the tick) and ``<prefix>/events``, keeps the newest view of every robot and
renders it with rich: pose, front point, command, pose age, held / stopped / lost and
why, and the loop's lateness. :func:`render` is a pure function of a :class:`View`.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from rich.console import Group
from rich.table import Table
from rich.text import Text

from fleetctl.agents.wire import Keys, decode_row, loads
from fleetctl.config import Fleet
from fleetctl.reasons import Hold
from fleetctl.sinks.telemetry import fleet_prefix

#: A robot whose row is older than this is shown as lost, s.
SILENT_S = 0.5


@dataclass
class RobotView:
    robot: str
    pose: tuple = (math.nan,) * 3
    front: tuple = (math.nan,) * 2
    v: float = math.nan
    w: float = math.nan
    pose_age_s: float = math.nan
    stopped: bool = False
    holds: tuple = ()
    lateness_s: float = math.nan
    tick: int = -1
    seen_s: float = -math.inf  # monotonic s of the last row


@dataclass
class View:
    fleet: str
    robots: dict[str, RobotView]
    events: deque = field(default_factory=lambda: deque(maxlen=8))
    source: str = "waiting"
    lateness_s: float = math.nan


def _f(x, fmt: str = "{:+.2f}") -> str:
    try:
        return "—" if x is None or not math.isfinite(float(x)) else fmt.format(float(x))
    except (TypeError, ValueError):
        return "—"


def update_from_state(view: View, state: dict, now_s: float) -> None:
    """A central run's ``fleetctl.FleetState`` message."""
    view.source = "central"
    late = state.get("lateness_s")
    view.lateness_s = float(late) if isinstance(late, (int, float)) else math.nan
    for r in state.get("robots", []):
        rv = view.robots.get(r.get("id"))
        if rv is None:
            continue
        pose = r.get("pose") or {}
        front = r.get("front") or {}
        rv.pose = (pose.get("x"), pose.get("y"), pose.get("theta"))
        rv.front = (front.get("x"), front.get("y"))
        rv.v, rv.w = r.get("v"), r.get("w")
        rv.pose_age_s = r.get("pose_age_s", math.nan)  # the telemetry's, beside FleetState
        rv.stopped = bool(r.get("stopped"))
        rv.holds = tuple(r.get("holds") or rv.holds)  # FleetState carries none: the events tell
        rv.tick, rv.seen_s = state.get("tick", -1), now_s
        rv.lateness_s = view.lateness_s


def update_from_row(view: View, row: dict, now_s: float) -> None:
    """A distributed run's agent row (``<prefix>/agent/<id>``, decoded)."""
    view.source = "agents"
    rv = view.robots.get(row.get("id"))
    if rv is None:
        return
    rv.pose = tuple(row.get("pose") or (math.nan,) * 3)
    rv.front = tuple(row.get("front") or (math.nan,) * 2)
    rv.v, rv.w = row.get("v"), row.get("w")
    rv.pose_age_s = row.get("pose_age_s")
    rv.stopped = bool(row.get("stopped"))
    rv.holds = tuple(row.get("holds") or ())
    rv.lateness_s = row.get("lateness_s")
    rv.tick, rv.seen_s = row.get("tick", -1), now_s


def update_from_event(view: View, event: dict) -> None:
    """An event: kept for the list, and a robot's holds followed (a central run's state has none)."""
    view.events.append(event)
    kind, cause = event.get("kind"), event.get("cause")
    for rid in event.get("robots") or ():
        rv = view.robots.get(rid)
        if rv is None:
            continue
        if kind in _HOLDS:
            rv.holds = tuple(sorted({*rv.holds, kind}))
        elif kind == "resume" and cause:
            rv.holds = tuple(h for h in rv.holds if h != cause)


_HOLDS = {h.value for h in Hold}


def render(view: View, now_s: float):
    """The view as a rich renderable (a table of robots and the latest events)."""
    table = Table(title=f"{view.fleet} — {view.source}", expand=False)
    for col in ("robot", "x, y, θ", "front", "v, w", "pose age", "state", "late"):
        table.add_column(col)
    for rv in view.robots.values():
        silent = now_s - rv.seen_s > SILENT_S
        if rv.tick < 0:
            state = Text("no data", style="dim")
        elif silent:
            state = Text(f"LOST (silent {now_s - rv.seen_s:.1f} s)", style="bold red")
        elif rv.stopped:
            state = Text("held: " + (", ".join(rv.holds) or "stopped"), style="yellow")
        else:
            state = Text("moving", style="green")
        x, y, th = rv.pose
        table.add_row(rv.robot, f"{_f(x)}, {_f(y)}, {_f(th)}", f"{_f(rv.front[0])}, {_f(rv.front[1])}",
                      f"{_f(rv.v)}, {_f(rv.w)}", _f(rv.pose_age_s, "{:.3f} s"), state,
                      _f(rv.lateness_s * 1e3 if isinstance(rv.lateness_s, (int, float)) else None, "{:.2f} ms"))
    lines = [Text(f"{_f(e.get('t'), '{:7.2f}')} {e.get('kind')}: {e.get('reason')} {e.get('robots') or ''}")
             for e in view.events]
    return Group(table, *lines)


class Watcher:
    """Subscriptions that keep a :class:`View` current."""

    def __init__(self, fleet: Fleet, session):
        self.keys = Keys(fleet_prefix(fleet.telemetry, fleet.name))
        self.ids = tuple(r.id for r in fleet.robots)
        self.view = View(fleet.name, {rid: RobotView(rid) for rid in self.ids})
        self.session = session
        self.lock = threading.Lock()

    def open(self) -> None:
        s, k = self.session, self.keys
        self._subs = [s.declare_subscriber(k.state, self._state), s.declare_subscriber(k.all_agents, self._row),
                      s.declare_subscriber(k.events, self._event)]

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()

    def _state(self, sample) -> None:
        o = loads(sample.payload.to_bytes())
        if o is not None:
            with self.lock:
                update_from_state(self.view, o, time.monotonic())

    def _row(self, sample) -> None:
        o = decode_row(sample.payload.to_bytes(), self.ids)
        if o is not None:
            with self.lock:
                update_from_row(self.view, o, time.monotonic())

    def _event(self, sample) -> None:
        o = loads(sample.payload.to_bytes())
        if o is not None:
            with self.lock:
                update_from_event(self.view, o)


def live(w: Watcher, rate_hz: float, once: bool = False, for_s: float = 1.0) -> None:
    from rich.console import Console
    from rich.live import Live

    console = Console()
    if once:
        threading.Event().wait(for_s)  # listen before printing one view
        with w.lock:
            console.print(render(w.view, time.monotonic()))
        return
    stop = threading.Event()
    with Live(console=console, refresh_per_second=rate_hz) as display:
        try:
            while not stop.wait(1.0 / rate_hz):
                with w.lock:
                    display.update(render(w.view, time.monotonic()))
        except KeyboardInterrupt:
            pass
