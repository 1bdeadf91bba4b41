"""The local map's nearest-line search: the compiled path against the plain one."""

from __future__ import annotations

import numpy as np
import pytest

from lidarslam.slam2d.localmap import PointMap, _matched_lines, estimate_normals, voxel_downsample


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


def _numpy_normals(points: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """The neighbourhood PCA written out in numpy, offset by offset (what the compiled moments replay)."""
    m = points.shape[0]
    max_gap = 0.1 + 0.05 * np.hypot(points[:, 0], points[:, 1])
    sums = np.zeros((5, m))
    good = np.ones(m, dtype=bool)
    for off in range(-window, window + 1):
        q = points[np.clip(np.arange(m) + off, 0, m - 1)] - points
        good &= np.hypot(q[:, 0], q[:, 1]) <= max_gap * max(1, abs(off))
        sums += [q[:, 0], q[:, 1], q[:, 0] ** 2, q[:, 1] ** 2, q[:, 0] * q[:, 1]]
    good &= (np.arange(m) >= window) & (np.arange(m) < m - window)
    mx, my, sxx, syy, sxy = sums / (2 * window + 1)
    cxx, cyy, cxy = sxx - mx**2, syy - my**2, sxy - mx * my
    tr, det = cxx + cyy, cxx * cyy - cxy**2
    disc = np.sqrt(np.maximum(tr**2 / 4.0 - det, 0.0))
    angle = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)
    ok = good & (tr / 2.0 + disc > 1e-8) & (tr / 2.0 - disc < 0.1 * (tr / 2.0 + disc))
    return np.column_stack((-np.sin(angle), np.cos(angle))), ok


@pytest.mark.parametrize("window", [1, 3])
def test_normals_of_walls_and_a_corner(window: int) -> None:
    rng = np.random.default_rng(5)
    t = np.linspace(0.2, 4.0, 120)
    wall_a = np.column_stack([t, np.full_like(t, 2.0)])  # along x: normal ±y
    wall_b = np.column_stack([np.full_like(t, 4.0), 2.0 - (t - 0.2) - (t[1] - t[0])])  # along y, on from the corner
    pts = np.vstack([wall_a, wall_b]) + rng.normal(scale=0.002, size=(240, 2))
    normals, ok = estimate_normals(pts, window)
    expected, expected_ok = _numpy_normals(pts, window)
    np.testing.assert_allclose(normals, expected, atol=1e-12)
    np.testing.assert_array_equal(ok, expected_ok)
    inner = np.r_[window + 2 : 110, 130 : 240 - window - 2]
    assert ok[inner].all() and not ok[:window].any()
    assert np.abs(normals[window + 2 : 110, 1]).min() > 0.99 and np.abs(normals[130 : 240 - window - 2, 0]).min() > 0.99
    assert not ok[119]  # the corner
    assert estimate_normals(pts[:2 * window], window)[1].sum() == 0  # too few points: none


@pytest.mark.parametrize("spread_m", [2.0, 2000.0])  # a table of every voxel, and too wide a map for one
def test_voxel_downsample_keeps_the_first_point_of_each_voxel(spread_m: float) -> None:
    rng = np.random.default_rng(11)
    pts = rng.uniform(-spread_m, spread_m, size=(3000, 2))
    pts[1500:] = pts[:1500] + rng.uniform(-0.01, 0.01, size=(1500, 2))  # later points in the same voxels
    keep = voxel_downsample(pts, 0.05)
    cells = np.floor(pts / 0.05).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    np.testing.assert_array_equal(keep, np.sort(first))
