"""The global map's outlier removal from one neighbour query (cloud.outlier_filtered) keeps exactly the points the
statistical filter then the radius filter keep, in their order, however the radius falls on the neighbours."""

from __future__ import annotations

import numpy as np
import pytest

from lidarslam.depth3d import cloud

NDArray = np.ndarray


def two_step(points: NDArray, **kw: float) -> NDArray:
    """The filters one after the other, as global_map ran them before."""
    kept = points[cloud.statistical_outlier_mask(points, neighbors=int(kw["neighbors"]), std_ratio=kw["std_ratio"])]
    return kept[cloud.radius_outlier_mask(kept, radius_m=kw["radius_m"], min_neighbors=int(kw["min_neighbors"]))]


def noisy_room(seed: int, n: int = 6000) -> NDArray:
    """Walls and a floor sampled at about 2 cm, with 1 cm noise, sparse outliers in the air and a few lone clumps."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 2, (2, n))
    wall = np.column_stack([u, np.zeros(n), v])
    floor = np.column_stack([u, v, np.zeros(n)])
    pts = np.vstack([wall, floor]) + rng.normal(0, 0.01, (2 * n, 3))
    air = rng.uniform(0, 2, (200, 3))
    clumps = np.repeat(rng.uniform(0, 2, (10, 3)), 3, axis=0) + rng.normal(0, 0.02, (30, 3))
    return cloud.voxel_downsample(np.vstack([pts, air, clumps]), 0.02)


KW = {"neighbors": 16, "std_ratio": 2.0, "radius_m": 0.05, "min_neighbors": 4}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_same_points_as_the_two_filters(seed: int) -> None:
    pts = noisy_room(seed)
    expected = two_step(pts, **KW)
    got = cloud.outlier_filtered(pts, **KW)  # type: ignore[arg-type]
    assert 0 < len(expected) < len(pts)
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("kw", [
    {"neighbors": 4, "std_ratio": 1.0, "radius_m": 0.05, "min_neighbors": 4},  # lists often end inside the radius
    {"neighbors": 16, "std_ratio": 0.5, "radius_m": 0.2, "min_neighbors": 12},  # many kept points dropped
    {"neighbors": 8, "std_ratio": 3.0, "radius_m": 0.01, "min_neighbors": 1},  # a radius under the spacing
])
def test_same_points_for_other_settings(kw: dict[str, float]) -> None:
    pts = noisy_room(3)
    np.testing.assert_array_equal(cloud.outlier_filtered(pts, **kw), two_step(pts, **kw))  # type: ignore[arg-type]


def test_neighbours_exactly_on_the_radius() -> None:
    """A grid at the radius's own spacing: every neighbour distance sits on the radius's edge (sent to the radius
    query), and duplicated points count as neighbours at distance 0, as the radius query counts them."""
    g = np.arange(8) * 0.05
    grid = np.array(np.meshgrid(g, g, g[:2], indexing="ij")).reshape(3, -1).T
    pts = np.vstack([grid, grid[:5], [[3.0, 3.0, 3.0]]])
    for k in (2, 4, 6):
        kw = {"neighbors": 16, "std_ratio": 2.0, "radius_m": 0.05, "min_neighbors": k}
        np.testing.assert_array_equal(cloud.outlier_filtered(pts, **kw), two_step(pts, **kw))  # type: ignore[arg-type]


def test_small_and_empty_clouds() -> None:
    few = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [1.0, 0, 0]])
    assert len(cloud.outlier_filtered(few, neighbors=16, min_neighbors=1)) == 3  # no statistics under 17 points
    assert cloud.outlier_filtered(np.zeros((0, 3))).shape == (0, 3)
    np.testing.assert_array_equal(cloud.outlier_filtered(few, workers=1), cloud.outlier_filtered(few, workers=2))
