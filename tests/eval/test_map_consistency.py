"""The reference-free map-consistency figures (lidarslam.eval.map_consistency) on synthetic maps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import EvalError
from lidarslam.eval.map_consistency import map_consistency, wall_thickness
from lidarslam.geometry import SE2
from lidarslam.slam2d.config import GridConfig
from lidarslam.slam2d.grid import OccupancyGrid, build_occupancy_grid


def corridor_map(pose_error: SE2 | None = None, *, seed: int = 0) -> tuple[OccupancyGrid, np.ndarray]:
    """The grid and the beam end points of a robot driving along x beside a 12 m wall at y = 2 and back;
    on the way back its pose is off by ``pose_error`` (the wall is drawn twice), ranges carry 1 cm of noise."""
    rng = np.random.default_rng(seed)
    angles = np.linspace(0.25, math.pi - 0.25, 120)
    origins, clouds = [], []
    for back in (False, True):
        for x in np.arange(-4.0, 4.01, 0.25):
            T_world_base = SE2(float(x), 0.0, 0.0)
            r = 2.0 / np.sin(angles) + rng.normal(0.0, 0.01, angles.size)
            ends = np.column_stack((r * np.cos(angles), r * np.sin(angles)))
            if back and pose_error is not None:
                T_world_base = pose_error @ T_world_base  # the map is drawn at the wrong pose
            origins.append(np.array([T_world_base.x, T_world_base.y]))
            clouds.append(T_world_base.apply(ends))
    return build_occupancy_grid(origins, clouds, GridConfig()), np.vstack(clouds)


def test_a_doubled_wall_is_thicker_and_fills_more_of_the_map() -> None:
    # the second pass draws the wall 20 cm closer to the robot: its rays never cross the first copy
    single = map_consistency(corridor_map()[0])
    doubled = map_consistency(corridor_map(SE2(0.0, -0.2, 0.0))[0])
    assert single.wall_thickness_m < 0.03
    assert doubled.wall_thickness_m > 0.07
    assert doubled.occupied_share > 1.3 * single.occupied_share


def test_a_copy_the_grid_erased_still_shows_in_the_end_points() -> None:
    # 20 cm further away: the second pass's rays mark the first copy free, the grid holds one wall
    grid, ends = corridor_map(SE2(0.0, 0.2, 0.0))
    assert map_consistency(grid).wall_thickness_m < 0.03
    single = map_consistency(*corridor_map())
    doubled = map_consistency(grid, ends)
    assert single.wall_thickness_m < 0.03
    assert doubled.wall_thickness_m > 0.07
    # and the grid keeps far fewer of the cells the beams hit: the second pass's rays cleared the first copy
    assert single.hits_kept_share > 0.7
    assert doubled.hits_kept_share < 0.7 * single.hits_kept_share
    assert math.isnan(map_consistency(grid).hits_kept_share)


def test_a_copy_beyond_the_radius_shows_only_in_the_occupied_share() -> None:
    single = map_consistency(*corridor_map())
    far = map_consistency(*corridor_map(SE2(0.0, -1.0, 0.0)))
    assert far.wall_thickness_m < 0.03  # each copy is straight and single within 0.3 m
    # twice the wall cells, but the shifted pass also observed 60 % more floor: the share rises by 10 % only
    assert far.occupied_cells > 1.7 * single.occupied_cells
    assert far.occupied_share > 1.05 * single.occupied_share


def test_a_rotated_second_pass_fans_the_wall_out() -> None:
    single = map_consistency(*corridor_map())
    bent = map_consistency(*corridor_map(SE2(0.0, 0.0, math.radians(3.0))))
    assert bent.wall_thickness_p90_m > 2 * single.wall_thickness_p90_m


def test_thickness_of_exact_lines_and_two_parallel_lines() -> None:
    x = np.arange(0.0, 5.0, 0.05)
    line = np.column_stack((x, 0.5 * x))
    np.testing.assert_allclose(wall_thickness(line, radius_m=0.3, min_neighbours=6, max_neighbours=32), 0.0,
                               atol=1e-6)  # fmt: skip
    pair = np.vstack([np.column_stack((x, np.zeros_like(x))), np.column_stack((x, np.full_like(x, 0.2)))])
    t = wall_thickness(pair, radius_m=0.3, min_neighbours=6, max_neighbours=32)
    assert float(np.median(t)) == pytest.approx(0.1, abs=0.02)  # half the gap when both lines are in reach


def test_observed_area_is_the_known_cells_in_square_metres() -> None:
    grid, ends = corridor_map()
    m = map_consistency(grid, ends)
    assert m.observed_area_m2 == pytest.approx(m.known_cells * 0.05**2)
    assert 10.0 < m.observed_area_m2 < 40.0  # about the 8 m x 2 m strip in front of the wall and its fringe


def test_an_empty_grid_is_refused() -> None:
    with pytest.raises(EvalError, match="no observed cell"):
        map_consistency(OccupancyGrid(np.zeros((4, 4), np.float32), 0.05, (0.0, 0.0)))
