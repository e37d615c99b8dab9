"""The contour error's nearest-vertex search (a k-d tree in numba) against brute force."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from servohil.controller import contour


def _paths(rng):
    yield rng.normal(size=(2500, 2))
    yield np.round(rng.normal(size=(2000, 2)), 1)  # many vertices at the same place
    yield np.column_stack([np.zeros(1500), np.linspace(0, 1, 1500)])  # all on one vertical
    yield np.repeat(rng.normal(size=(400, 2)), 3, axis=0)
    t = np.arange(20000) * 1e-3
    yield np.column_stack([np.sin(t), 1 - np.cos(t)])  # a circle traced three times
    yield rng.normal(size=(3, 2))


def test_nearest_vertex_is_the_first_of_the_nearest():
    rng = np.random.default_rng(7)
    for path in _paths(rng):
        pts = np.vstack([rng.normal(size=(200, 2)),
                         path[rng.integers(0, len(path), 200)] + rng.normal(scale=1e-3,
                                                                              size=(200, 2)),
                         path[:50]])
        c = contour.ContourPath(path)
        idx = contour._nearest(pts[:, 0].copy(), pts[:, 1].copy(), *c._xy, *c.tree)
        for k, p in enumerate(pts):
            ex, ey = path[:, 0] - p[0], path[:, 1] - p[1]
            d = ex * ex + ey * ey
            assert idx[k] == np.flatnonzero(d == d.min())[0], k
        dist_kd, _ = cKDTree(path).query(pts)
        assert np.allclose(np.hypot(*(path[idx] - pts).T), dist_kd, rtol=1e-12, atol=0)


@pytest.mark.parametrize("n", [1, 2, 9, 17])
def test_short_paths(n):
    path = np.column_stack([np.arange(n, dtype=float), np.zeros(n)])
    d = contour.contour_error(np.array([[0.5, 2.0], [-1.0, 0.0]]), path)
    assert d[1] == pytest.approx(1.0)
    assert d[0] == pytest.approx(2.0 if n > 1 else np.hypot(0.5, 2.0))


def test_distance_is_the_polyline_distance_near_a_dense_path():
    """Close to a densely sampled path (the case the contour error is for) the distance to
    the two segments at the nearest vertex is the distance to the whole polyline."""
    rng = np.random.default_rng(11)
    t = np.arange(6000) * 1e-3
    path = np.column_stack([np.sin(t), 1 - np.cos(t)])  # most of a circle, no crossing
    pts = path[rng.integers(0, len(path), 300)] + rng.normal(scale=1e-4, size=(300, 2))
    a, b = path[:-1], path[1:]
    ab = b - a
    got = contour.ContourPath(path).distance(pts)
    for k, p in enumerate(pts):
        s = np.clip(((p - a) * ab).sum(axis=1) / (ab * ab).sum(axis=1), 0.0, 1.0)
        brute = np.hypot(*(p - (a + s[:, None] * ab)).T).min()
        assert got[k] == pytest.approx(brute, rel=1e-9, abs=1e-15), k
