"""What reaches an agent on Zenoh's threads, kept for its tick: pose frames by number, each
neighbour's last broadcasts by tick, which neighbours' agents are gone, and the start.
Every entry is stamped on arrival (the agent's monotonic ns); a change wakes a lock-step
agent waiting for its tick's inputs."""

from __future__ import annotations

import threading

from fleetctl.agents.wire import BroadcastMsg, FrameMsg

#: Frames and broadcasts kept per sender, by number.
KEEP_TICKS = 4


class Inbox:
    def __init__(self, keep_frames: bool) -> None:
        self.cv = threading.Condition()
        self.keep_frames = keep_frames  # lock-step: tick k needs frame k, not the newest
        self.frames: dict[int, tuple[FrameMsg, int]] = {}
        self.newest_frame: tuple[FrameMsg, int] | None = None
        self.heard: dict[str, dict[int, tuple[BroadcastMsg, int]]] = {}
        self.gone: set[str] = set()
        self.start_wall_ns: int | None = None
        self.started = threading.Event()

    def frame(self, msg: FrameMsg, rx_ns: int) -> None:
        with self.cv:
            self.newest_frame = (msg, rx_ns)
            if self.keep_frames and msg.frame >= 0:
                self.frames[msg.frame] = (msg, rx_ns)
                _prune(self.frames, msg.frame)
            self.cv.notify_all()

    def broadcast(self, msg: BroadcastMsg, rx_ns: int) -> None:
        with self.cv:
            mine = self.heard.setdefault(msg.robot, {})
            mine[msg.tick] = (msg, rx_ns)
            _prune(mine, msg.tick)
            self.cv.notify_all()

    def agent(self, robot: str, up: bool) -> None:
        with self.cv:
            (self.gone.discard if up else self.gone.add)(robot)
            self.cv.notify_all()

    def start(self, t0_wall_ns: int) -> None:
        if self.start_wall_ns is None:
            self.start_wall_ns = t0_wall_ns
            self.started.set()

    def wake(self) -> None:
        self.started.set()
        with self.cv:
            self.cv.notify_all()

    def newest(self, rid: str) -> tuple[BroadcastMsg, int] | None:
        mine = self.heard.get(rid)
        return mine[max(mine)] if mine else None


def _prune(by_number: dict, newest: int) -> None:
    """Drop the entries older than KEEP_TICKS before ``newest``; looked for only once there
    are more than KEEP_TICKS + 1 of them (each arrival calls this, on Zenoh's thread)."""
    if len(by_number) > KEEP_TICKS + 1:
        for old in [k for k in by_number if k < newest - KEEP_TICKS]:
            del by_number[old]
