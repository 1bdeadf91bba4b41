"""Branch and bound over a submap's likelihood grid: the compiled node scores and the search they serve."""

from __future__ import annotations

import numpy as np

from lidarslam.geometry import SE2
from lidarslam.slam2d.branch_bound import LikelihoodGrid


def _numpy_scores(grid: np.ndarray, cells: np.ndarray, rot: np.ndarray, off: np.ndarray) -> np.ndarray:
    """The node scores as numpy computes them: gather with clipped indices, float32 mean per node."""
    h, w = grid.shape
    cx = np.clip(cells[rot, :, 0] + off[:, None, 0].astype(np.int32), 0, h - 1)
    cy = np.clip(cells[rot, :, 1] + off[:, None, 1].astype(np.int32), 0, w - 1)
    return grid.ravel().take(cx * w + cy).mean(axis=1).astype(np.float64)


def _room(n: int = 400) -> np.ndarray:
    t = np.linspace(0.0, 4.0, n, endpoint=False)
    side = np.floor(t).astype(int)
    u = t - side
    corners = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 4.0], [0.0, 4.0], [0.0, 0.0]])
    return corners[side] + u[:, None] * (corners[side + 1] - corners[side])


def test_node_scores_equal_numpy_to_the_last_bit() -> None:
    rng = np.random.default_rng(3)
    field = LikelihoodGrid(_room(), resolution_m=0.05, sigma_m=0.05, levels=4)
    for level in range(field.levels + 1):
        for n_points in (1, 7, 8, 100, 128, 129, 300, 1031):
            cells = rng.integers(-20, 200, size=(5, n_points, 2)).astype(np.int32)
            rot = rng.integers(0, 5, size=64)
            off = rng.integers(-40, 40, size=(64, 2))
            got = field._score(level, cells, rot, off)
            np.testing.assert_array_equal(got, _numpy_scores(field.grids[level], cells, rot, off))


def test_search_recovers_a_known_offset() -> None:
    room = _room()
    field = LikelihoodGrid(room, resolution_m=0.05, sigma_m=0.05)
    truth = SE2(0.3, -0.2, 0.05)
    query = truth.inverse().apply(room)
    found = field.search(query, SE2(0.0, 0.0, 0.0), window_m=0.6, window_rad=0.15, min_score=0.5)
    assert found is not None
    assert abs(found.T_map_query.x - truth.x) < 0.06 and abs(found.T_map_query.y - truth.y) < 0.06
    assert abs(found.T_map_query.theta - truth.theta) < 0.02
    assert found.score > 0.9
