"""The newest usable pose of every robot, from the frames a pose source delivers."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fleetctl.types import PoseFrame


class FleetPoses:
    """The newest usable pose of every robot, from the frames a pose source delivers."""

    def __init__(self, bodies: Sequence[str], timeout_s: float):
        n = len(bodies)
        self.bodies = list(bodies)
        self.timeout_s = timeout_s
        self.pose = np.zeros((n, 3))  # x, y (m), θ (rad) of the wheel axis, control frame
        self.pose_ns = np.full(n, -(2**62), dtype=np.int64)
        self.seen = np.zeros(n, dtype=bool)  # ever tracked
        self.tracked = np.zeros(n, dtype=bool)  # tracked in the newest frame
        self._frame_ns = -(2**62)
        self._index = {body: k for k, body in enumerate(self.bodies)}
        self._names: tuple | None = None  # the body names of the last array frame, and where they go
        self._rows = self._cols = np.zeros(0, dtype=np.intp)
        self._in_order = False  # the frame's bodies are the fleet's, in fleet order
        self._every = False  # every robot tracked in the newest frame, and seen
        self._fresh = np.ones(n, dtype=bool)  # every robot fresh: shared by the ticks, so read-only
        self._fresh.flags.writeable = False
        self._ones = np.ones(n)  # 1 × age = age, exactly

    def update(self, frame: PoseFrame, now_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(fresh, age s) per robot. Fresh: tracked and younger than the timeout; a body the
        newest frame marks untracked is stale at once, not after the timeout."""
        if frame.capture_ns > self._frame_ns:
            self._frame_ns = frame.capture_ns
            arrays = getattr(frame.bodies, "arrays", None)
            if arrays is not None:
                if self._update_arrays(*arrays(), frame.capture_ns):  # every pose from this frame
                    age_s = (now_ns - frame.capture_ns) * 1e-9
                    return self._fresh if age_s <= self.timeout_s else ~self._fresh, self._ones * age_s
                age = (now_ns - self.pose_ns) * 1e-9
                return self.seen & self.tracked & (age <= self.timeout_s), age
            self._every = False
            for k, body in enumerate(self.bodies):
                pose = frame.bodies.get(body)
                if pose is None:
                    continue
                self.tracked[k] = pose.valid
                if pose.valid:
                    self.pose[k] = (pose.x, pose.y, pose.theta)
                    self.pose_ns[k] = frame.capture_ns
                    self.seen[k] = True
        age = (now_ns - self.pose_ns) * 1e-9
        return self.seen & self.tracked & (age <= self.timeout_s), age

    def _update_arrays(self, names: tuple, pose: np.ndarray, valid: np.ndarray, capture_ns: int) -> bool:
        """The body-by-body update above, for a frame given as arrays (same values); whether
        it gave every robot a tracked pose."""
        if names is not self._names:
            found = [(self._index[name], j) for j, name in enumerate(names) if name in self._index]
            self._rows = np.array([k for k, _ in found], dtype=np.intp)
            self._cols = np.array([j for _, j in found], dtype=np.intp)
            self._names = names
            self._in_order = list(names) == self.bodies
        if self._in_order and np.count_nonzero(valid) == len(valid):  # the usual frame: every body, tracked
            if not self._every:
                self.tracked.fill(True)
                self.seen.fill(True)
                self._every = True
            self.pose[:] = pose
            self.pose_ns.fill(capture_ns)
            return True
        self._every = False
        rows, cols = self._rows, self._cols
        ok = valid[cols]
        self.tracked[rows] = ok
        rows, cols = rows[ok], cols[ok]
        self.pose[rows] = pose[cols]
        self.pose_ns[rows] = capture_ns
        self.seen[rows] = True
        return False
