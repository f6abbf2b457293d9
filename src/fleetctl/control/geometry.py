"""Plane geometry over the fleet: pairwise distances, close pairs, convex hulls, the arena's fence.

Points are rows of (n×2) arrays in metres, control frame.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist


@functools.lru_cache(maxsize=8)
def pair_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(r, s) of every pair r < s of n robots, in ``np.triu_indices`` order (built once per n)."""
    return np.triu_indices(n, 1)


def pairwise_distances(z: np.ndarray) -> np.ndarray:
    """‖z_r − z_s‖ for r < s, in ``pair_indices`` order. scipy's pdist above a few dozen
    robots, where its C loop wins; below that its call overhead dominates (measured)."""
    if len(z) > 24:
        return pdist(z)
    return pair_distances(z, *pair_indices(len(z)))


def inside_hull(points: np.ndarray, hull_points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """For each point, whether it lies in the convex hull of ``hull_points``."""
    outline, polygon = hull_outline(hull_points)
    if polygon:
        edges = np.roll(outline, -1, axis=0) - outline
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)  # outward: the outline is counter-clockwise
        normals /= np.hypot(normals[:, 0], normals[:, 1])[:, None]
        return np.all((points @ normals.T) - np.einsum("ek,ek->e", normals, outline) <= tol, axis=1)
    a, b = hull_points.min(axis=0), hull_points.max(axis=0)
    if len(hull_points) == 1:
        return np.all(np.abs(points - a) <= tol, axis=1)
    p0, p1 = hull_points[0], hull_points[np.argmax(np.linalg.norm(hull_points - hull_points[0], axis=1))]
    d = p1 - p0
    cross = np.abs((points - p0) @ np.array([-d[1], d[0]]))
    box = np.all((points >= a - tol) & (points <= b + tol), axis=1)
    return (cross <= tol * max(1.0, np.linalg.norm(d))) & box


def hull_outline(points: np.ndarray) -> tuple[np.ndarray, bool]:
    """The convex hull's vertices, counter-clockwise, and whether it is a polygon (False: a
    segment or a point, returned as the points themselves).

    Andrew's monotone chain: for a fleet's few leaders about a tenth of a Qhull call
    (measured: 12 against 111 µs for 4 points), and exactly collinear points are a segment.
    """
    order = sorted(range(len(points)), key=lambda k: (points[k, 0], points[k, 1]))
    xy = [(float(points[k, 0]), float(points[k, 1])) for k in order]
    ring = _chain(xy, range(len(xy))) + _chain(xy, reversed(range(len(xy))))
    if len(ring) < 3:
        return points, False
    return points[[order[k] for k in ring]], True


def _chain(xy: list[tuple[float, float]], seq) -> list[int]:
    """One half of the monotone chain: the indices that turn left, but the last."""
    out: list[int] = []
    for k in seq:
        while len(out) >= 2 and _turn(xy[out[-2]], xy[out[-1]], xy[k]) <= 0:
            out.pop()
        out.append(k)
    return out[:-1]


def _turn(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    """> 0 when o → a → b turns left (counter-clockwise)."""
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def inside_fence(points: np.ndarray, fence: Any) -> np.ndarray:
    """Whether each point is inside the fence (``min``/``max`` box or convex ``polygon``)
    shrunk by its ``margin``."""
    return fence_test(fence)(points)


def fence_test(fence: Any) -> Callable[[np.ndarray], np.ndarray]:
    """:func:`inside_fence` of one fence, its arrays built once (the gate asks every tick)."""
    m = fence.margin
    if fence.polygon is None:
        lo, hi = np.array(fence.min) + m, np.array(fence.max) - m
        return lambda points: np.all((points >= lo) & (points <= hi), axis=1)
    poly = np.array(fence.polygon)
    edges = np.roll(poly, -1, axis=0) - poly
    area2 = np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=-1) * (1 if area2 > 0 else -1)  # outward
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    # depth of each point below each edge: ≥ 0 inside
    return lambda points: np.all(np.einsum("ek,pek->pe", normals, poly[None, :, :] - points[:, None, :]) >= m, axis=1)


def pair_distances(z: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """‖z_r − z_s‖ for the given pairs, m (rows picked by ``np.take``: ~10× faster than z[r])."""
    d = np.take(z, r, axis=0) - np.take(z, s, axis=0)
    return np.hypot(d[:, 0], d[:, 1])


@dataclass(frozen=True, slots=True)
class ClosePairs:
    """What one neighbour search found: (r, s), r < s, every pair of known points at most
    ``radius`` apart (m), with their distances as :func:`pair_distances` computes them."""

    r: np.ndarray
    s: np.ndarray
    distance: np.ndarray
    radius: float

    def within(self, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(r, s, distance) of the pairs closer than ``radius``, or None when this search
        does not surely hold them all (its radius not larger, by more than the rounding of
        a distance, whatever the search's own arithmetic)."""
        if not radius * (1 + 1e-9) < self.radius:
            return None
        keep = (self.distance < radius).nonzero()[0]
        return self.r[keep], self.s[keep], self.distance[keep]


#: Up to this many points, close pairs are looked for among all k²/2 pairs: cheaper than a
#: tree, and in the very order of a KD-tree this small (scipy's leaf size: one leaf, pairs
#: listed r, then s, ascending), so sums over the pairs stay bit for bit those of a tree.
DENSE_PAIRS_MAX = 16


def close_pairs(z: np.ndarray, radius: float, known: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(r, s), r < s, of every pair of points at most ``radius`` apart, among the rows of z
    (k×2) that ``known`` marks (None: all; the others may be NaN): the fleet's one neighbour
    search (the law's repulsion, the gate's distance rule).

    Up to DENSE_PAIRS_MAX points, among all pairs; above, with a KD-tree (O(k log k), not
    O(k²)), in the order of its ``query_pairs``.
    """
    if known is not None and np.count_nonzero(known) < len(known):
        idx = np.flatnonzero(known)
        r, s = _close_pairs(z[idx], radius)
        return idx[r], idx[s]
    return _close_pairs(z, radius)


def _close_pairs(z: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    if len(z) <= DENSE_PAIRS_MAX:
        r, s = pair_indices(len(z))
        x, y = z[:, 0], z[:, 1]  # a column's elements, picked: cheaper than rows of z
        dx, dy = x[r] - x[s], y[r] - y[s]
        keep = (dx * dx + dy * dy <= radius * radius).nonzero()[0]
        return r[keep], s[keep]
    pairs = cKDTree(z).query_pairs(radius, output_type="ndarray")
    return pairs[:, 0], pairs[:, 1]
