"""The log-odds occupancy grid by ray casting, on a square room with exact geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import SlamError
from lidarslam.slam2d.config import GridConfig
from lidarslam.slam2d.grid import build_occupancy_grid


def _room_scan(origin: np.ndarray, half: float = 2.0, beams: int = 720) -> np.ndarray:
    """End points of beams from ``origin`` onto the walls of the square [-half, half]^2."""
    a = np.linspace(-math.pi, math.pi, beams, endpoint=False)
    d = np.column_stack((np.cos(a), np.sin(a)))
    with np.errstate(divide="ignore"):
        tx = np.where(d[:, 0] > 0, (half - origin[0]) / d[:, 0], (-half - origin[0]) / d[:, 0])
        ty = np.where(d[:, 1] > 0, (half - origin[1]) / d[:, 1], (-half - origin[1]) / d[:, 1])
    t = np.minimum(np.abs(tx), np.abs(ty))
    return origin + d * t[:, None]


def test_walls_occupied_inside_free_outside_unknown() -> None:
    origins = [np.array([0.0, 0.0]), np.array([0.5, -0.5])]
    clouds = [_room_scan(o) for o in origins]
    grid = build_occupancy_grid(origins, clouds, GridConfig(resolution_m=0.05, margin_m=0.5))
    p = grid.probabilities()

    def prob(x: float, y: float) -> float:
        r, c = grid.cell_of(np.array([[x, y]]))[0]
        return float(p[r, c])

    assert prob(0.3, 0.3) < 0.35  # crossed by the rays of both scans: free (2 x -0.4 log-odds)
    assert prob(2.0 + 1e-3, 0.7) > 0.65  # the cell holding the wall x = 2 (it spans [2.0, 2.05)): occupied
    assert prob(-2.0 + 1e-3, -1.1) > 0.65
    assert prob(2.3, 0.0) == pytest.approx(0.5)  # behind the wall: never observed
    assert not grid.observed()[grid.cell_of(np.array([[2.3, 0.0]]))[0][0], grid.cell_of(np.array([[2.3, 0.0]]))[0][1]]
    assert grid.resolution_m == 0.05


def test_beams_beyond_max_range_are_dropped_and_mismatch_raises() -> None:
    origin = np.array([0.0, 0.0])
    grid = build_occupancy_grid([origin], [_room_scan(origin)], GridConfig(max_range_m=2.5, margin_m=0.2))
    corner = grid.cell_of(np.array([[1.99, 1.99]]))[0]  # 2.8 m away: beyond max range
    assert grid.probabilities()[corner[0], corner[1]] == pytest.approx(0.5)
    with pytest.raises(SlamError, match="one origin per scan"):
        build_occupancy_grid([origin], [], GridConfig())
