"""Contour error: the distance from the actual XY point to the reference path.

Not the per-axis error: a point that lags along the path but lies on it has zero
contour error.  The path is the reference sampled densely (every Ts) as a polyline;
each point's distance is taken to the two segments next to its nearest vertex (a
k-d tree finds the vertex), which is the exact polyline distance wherever the
segments are shorter than the distance to any other part of the path.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    s = np.einsum("ij,ij->i", p - a, ab) / np.where(denom > 0, denom, 1.0)
    s = np.clip(np.where(denom > 0, s, 0.0), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * ab), axis=1)


class ContourPath:
    """A reference path with its k-d tree built once, for distances in batches."""

    def __init__(self, path: np.ndarray) -> None:
        self.path = np.asarray(path, dtype=float)
        self.tree = cKDTree(self.path) if self.path.shape[0] > 1 else None

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance of each row of ``points`` (n, 2) to the polyline, same units."""
        path = self.path
        if self.tree is None:
            return np.linalg.norm(points - path[0], axis=1)
        _, idx = self.tree.query(points)
        lo = np.clip(idx - 1, 0, path.shape[0] - 2)
        hi = np.clip(idx, 0, path.shape[0] - 2)
        d1 = _segment_distance(points, path[lo], path[lo + 1])
        d2 = _segment_distance(points, path[hi], path[hi + 1])
        return np.minimum(d1, d2)


def contour_error(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each row of ``points`` (n, 2) to the polyline ``path`` (m, 2), same units."""
    return ContourPath(path).distance(points)
