"""Contour error: the distance from the actual XY point to the reference path.

Not the per-axis error: a point that lags along the path but lies on it has zero
contour error.  The path is the reference sampled densely (every Ts) as a polyline;
each point's distance is taken to the two segments next to its nearest vertex (a
k-d tree finds the vertex; among vertices at the same distance, the first in path
order), which is the exact polyline distance wherever the segments are shorter than
the distance to any other part of the path.
"""

from __future__ import annotations

import math

import numpy as np

from servohil.numba_start import njit

LEAF = 8  # vertices per leaf of the k-d tree


@njit(cache=True, inline="always")
def _before(key: np.ndarray, a: int, b: int) -> bool:
    """Vertex a sorts before b: by ``key``, then by index (so no two are equal)."""
    return key[a] < key[b] or (key[a] == key[b] and a < b)


@njit(cache=True)
def _select(order: np.ndarray, lo: int, hi: int, kth: int, key: np.ndarray) -> None:
    """Quickselect: ``order[lo:hi]`` reordered so that position kth holds the vertex of that
    rank (by `_before`), those before it at smaller positions, those after at larger."""
    while hi - lo > 2:
        mid = (lo + hi) // 2
        a, b, c = order[lo], order[mid], order[hi - 1]
        if _before(key, b, a):
            a, b = b, a
        if _before(key, c, b):
            b = a if _before(key, c, a) else c
        pivot = b  # the median of the three
        i, j = lo, hi - 1
        while i <= j:
            while _before(key, order[i], pivot):
                i += 1
            while _before(key, pivot, order[j]):
                j -= 1
            if i <= j:
                order[i], order[j] = order[j], order[i]
                i += 1
                j -= 1
        if kth <= j:
            hi = j + 1
        elif kth >= i:
            lo = i
        else:
            return
    if hi - lo == 2 and _before(key, order[lo + 1], order[lo]):
        order[lo], order[lo + 1] = order[lo + 1], order[lo]


@njit(cache=True, inline="always")
def _box_distance2(box: np.ndarray, node: int, x: float, y: float) -> float:
    """Squared distance from (x, y) to a node's bounding box: no vertex in it is nearer."""
    dx = max(box[node, 0] - x, 0.0, x - box[node, 1])
    dy = max(box[node, 2] - y, 0.0, y - box[node, 3])
    return dx * dx + dy * dy


@njit(cache=True)
def _build(xs, ys):
    """A k-d tree over the vertices: a permutation and, per node, its range, children, box."""
    m = xs.shape[0]
    order = np.arange(m)
    cap = 4 * (m // LEAF + 1) + 1  # every leaf holds more than LEAF / 2 vertices
    start = np.zeros(cap, np.int64)
    end = np.zeros(cap, np.int64)
    left = np.full(cap, -1, np.int64)
    box = np.zeros((cap, 4))
    stack = np.zeros(128, np.int64)
    end[0] = m
    nodes, top = 1, 1
    while top:
        top -= 1
        node = stack[top]
        lo, hi = start[node], end[node]
        x0 = x1 = xs[order[lo]]
        y0 = y1 = ys[order[lo]]
        for i in range(lo + 1, hi):
            v = order[i]
            x0, x1 = min(x0, xs[v]), max(x1, xs[v])
            y0, y1 = min(y0, ys[v]), max(y1, ys[v])
        box[node, 0], box[node, 1], box[node, 2], box[node, 3] = x0, x1, y0, y1
        if hi - lo <= LEAF:
            continue
        mid = (lo + hi) // 2
        _select(order, lo, hi, mid, xs if x1 - x0 >= y1 - y0 else ys)
        left[node] = nodes  # the right child is nodes + 1
        start[nodes], end[nodes], start[nodes + 1], end[nodes + 1] = lo, mid, mid, hi
        stack[top], stack[top + 1] = nodes, nodes + 1
        top += 2
        nodes += 2
    return order, start, end, left, box


@njit(cache=True)
def _nearest(px, py, xs, ys, order, start, end, left, box):
    """Index of each point's nearest vertex; among equally near ones, the first in path order."""
    out = np.empty(px.shape[0], np.int64)
    stack = np.zeros(128, np.int64)
    for k in range(px.shape[0]):
        x, y = px[k], py[k]
        best, best_i = np.inf, -1
        stack[0] = 0
        top = 1
        while top:
            top -= 1
            node = stack[top]
            if _box_distance2(box, node, x, y) > best:
                continue
            if left[node] < 0:
                for i in range(start[node], end[node]):
                    v = order[i]
                    ex, ey = xs[v] - x, ys[v] - y
                    d = ex * ex + ey * ey
                    if d < best or (d == best and v < best_i):
                        best, best_i = d, v
                continue
            a, b = left[node], left[node] + 1
            if _box_distance2(box, a, x, y) > _box_distance2(box, b, x, y):
                a, b = b, a
            stack[top], stack[top + 1] = b, a  # the nearer child first
            top += 2
        out[k] = best_i
    return out


@njit(cache=True, inline="always")
def _segment_distance(x: float, y: float, ax: float, ay: float, bx: float, by: float) -> float:
    """Distance from (x, y) to the segment a-b (to a when it has no length)."""
    abx, aby = bx - ax, by - ay
    denom = abx * abx + aby * aby
    s = 0.0
    if denom > 0:
        s = min(max(((x - ax) * abx + (y - ay) * aby) / denom, 0.0), 1.0)
    ex, ey = x - (ax + s * abx), y - (ay + s * aby)
    return math.sqrt(ex * ex + ey * ey)


@njit(cache=True)
def _distances(px, py, xs, ys, order, start, end, left, box):
    """Each point's distance to the two segments next to its nearest vertex (`_nearest`)."""
    idx = _nearest(px, py, xs, ys, order, start, end, left, box)
    last = xs.shape[0] - 2
    out = np.empty(px.shape[0])
    for k in range(px.shape[0]):
        x, y, i = px[k], py[k], idx[k]
        lo, hi = min(max(i - 1, 0), last), min(max(i, 0), last)
        out[k] = min(_segment_distance(x, y, xs[lo], ys[lo], xs[lo + 1], ys[lo + 1]),
                     _segment_distance(x, y, xs[hi], ys[hi], xs[hi + 1], ys[hi + 1]))
    return out


class ContourPath:
    """A reference path with its k-d tree built once, for distances in batches."""

    def __init__(self, path: np.ndarray) -> None:
        self.path = np.asarray(path, dtype=float)
        self._xy = (np.ascontiguousarray(self.path[:, 0]), np.ascontiguousarray(self.path[:, 1]))
        self.tree = _build(*self._xy) if self.path.shape[0] > 1 else None

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance of each row of ``points`` (n, 2) to the polyline, same units."""
        path = self.path
        points = np.asarray(points, dtype=float)
        if self.tree is None:
            return np.linalg.norm(points - path[0], axis=1)
        return _distances(np.ascontiguousarray(points[:, 0]),
                          np.ascontiguousarray(points[:, 1]), *self._xy, *self.tree)


def contour_error(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each row of ``points`` (n, 2) to the polyline ``path`` (m, 2), same units."""
    return ContourPath(path).distance(points)
