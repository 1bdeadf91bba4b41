"""The local map's nearest-line search: the compiled path against the plain one."""

from __future__ import annotations

import numpy as np
import pytest

from lidarslam.slam2d.localmap import PointMap, _matched_lines, estimate_normals


def _wall_map(rng: np.random.Generator) -> PointMap:
    t = np.linspace(0.0, 6.0, 400)
    pts = np.vstack([np.column_stack([t, np.zeros_like(t)]), np.column_stack([np.zeros_like(t), t])])
    pts = pts + rng.normal(scale=0.005, size=pts.shape)
    normals, _ = estimate_normals(pts, 3)
    return PointMap(pts, normals)


@pytest.mark.parametrize("threshold", [0.05, 0.2, 0.5])
def test_compiled_matching_equals_the_nearest_point_search(threshold: float) -> None:
    rng = np.random.default_rng(3)
    local_map = _wall_map(rng)
    scan = rng.uniform(-0.5, 6.5, size=(300, 2))
    x = np.array([0.03, -0.02, 0.01])
    px, py, nx, ny, nq = _matched_lines(local_map, scan, x, threshold, 0.5, np.empty_like(scan))
    # the same by the plain search: move, nearest, gather
    c, s = np.cos(x[2]), np.sin(x[2])
    moved = np.column_stack([c * scan[:, 0] - s * scan[:, 1] + x[0], s * scan[:, 0] + c * scan[:, 1] + x[1]])
    idx = local_map.nearest(moved, threshold, 0.5)
    ok = idx >= 0
    cols = local_map.normal_columns()
    assert 0 < ok.sum() < len(scan)
    np.testing.assert_array_equal(px, scan[ok, 0])
    np.testing.assert_array_equal(py, scan[ok, 1])
    for got, col in zip((nx, ny, nq), cols, strict=True):
        np.testing.assert_array_equal(got, col[idx[ok]])
