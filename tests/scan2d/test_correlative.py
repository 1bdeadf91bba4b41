"""Correlative scan matching: tables, exactness of the branch and bound, wide windows, covariance."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from pair_builders import laser_pair, pose_errors

from lidarslam.errors import ConfigError, MatchError
from lidarslam.geometry import SE2
from lidarslam.scan2d.correlative import CorrelativeConfig, CorrelativeMatcher, correlative_match_points
from lidarslam.scan2d.likelihood_field import LikelihoodField, densify_polyline
from lidarslam.sim import sensors, worlds


def test_tables_hold_the_likelihood_and_its_upper_bound() -> None:
    ref = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, -0.3]])
    cfg = CorrelativeConfig(resolution_m=0.05, sigma_m=0.1, coarse_factor=4)
    m = CorrelativeMatcher(ref, cfg, ordered=False).field
    # the cell holding a reference point is near log-likelihood 0; far cells are at the floor
    cell = np.floor((ref[1] - m.origin) / cfg.resolution_m).astype(int)
    assert m.fine[cell[0], cell[1]] > -0.5 * (0.5 * 0.05 * math.sqrt(2) / 0.1) ** 2 - 1e-6
    assert m.fine.min() == pytest.approx(-0.5 * cfg.floor_sigmas**2)
    # a coarse cell c bounds every fine cell c .. c + k - 1, at every level
    nx, ny = m.fine.shape
    for k in (cfg.coarse_factor, cfg.coarse_factor * cfg.level_factor):
        coarse = m.table(k).reshape(nx, ny)
        for i, j in [(0, 0), (cell[0] - 2, cell[1] - 3), (nx - 2, ny - 1)]:
            assert coarse[i, j] == pytest.approx(m.fine[i : i + k, j : j + k].max())


def test_densify_fills_short_segments_only() -> None:
    pts = np.array([[0.0, 0.0], [0.1, 0.0], [5.0, 0.0]])
    dense = densify_polyline(pts, 0.02, 0.5)
    # new points only inside the 0.1 m segment, none across the 4.9 m jump, spaced <= 2 cm
    assert np.all((dense[3:, 0] > 0.0) & (dense[3:, 0] < 0.1))
    xs = np.sort(dense[dense[:, 0] <= 0.1, 0])
    assert xs.size >= 6 and np.diff(xs).max() <= 0.02 + 1e-12


def test_branch_and_bound_finds_the_exhaustive_optimum() -> None:
    path = worlds.office_path(3)
    ref, cur, truth = laser_pair(sensors.HOKUYO_URG, path[0], path[1], seed=3)
    initial = truth @ SE2(0.06, -0.05, math.radians(2.0))
    fast = correlative_match_points(ref, cur, initial, window_xy_m=0.12, window_theta_rad=math.radians(3))
    # coarse_factor=1: every block is one fine cell, so the search is plain exhaustive
    exhaustive = correlative_match_points(
        ref, cur, initial, window_xy_m=0.12, window_theta_rad=math.radians(3), config=CorrelativeConfig(coarse_factor=1)
    )
    assert fast.T_ref_cur.as_vector() == pytest.approx(exhaustive.T_ref_cur.as_vector(), abs=1e-9)
    assert fast.details["blocks_expanded"] < fast.details["blocks"]


@pytest.mark.parametrize("refine", [0, 3])
def test_best_pose_is_the_match_pose_and_score(refine: int) -> None:
    path = worlds.office_path(3)
    ref, cur, truth = laser_pair(sensors.HOKUYO_URG, path[0], path[1], seed=5)
    matcher = CorrelativeMatcher(ref, CorrelativeConfig(refine_iterations=refine), ordered=False)
    initial = truth @ SE2(0.1, 0.08, math.radians(-4.0))
    full = matcher.match(cur, initial, window_xy_m=0.3, window_theta_rad=math.radians(8))
    pose, score = matcher.best_pose(cur, initial, window_xy_m=0.3, window_theta_rad=math.radians(8))
    assert pose == full.T_ref_cur and score == full.score
    assert pose_errors(truth, pose)[0] < 0.02


@pytest.mark.parametrize("sensor", [sensors.SICK_LMS, sensors.RPLIDAR_A2], ids=lambda s: s.name)
def test_recovers_a_known_motion_from_a_perturbed_guess(sensor) -> None:
    path = worlds.office_path(3)
    ref, cur, truth = laser_pair(sensor, path[0], path[1], seed=1)
    result = correlative_match_points(ref, cur, truth @ SE2(0.09, -0.1, math.radians(5.0)))
    dt, dr = pose_errors(truth, result.T_ref_cur)
    assert dt < 0.015 and dr < 0.2, (dt, dr)
    assert result.method == "csm" and result.converged
    assert 0.5 < result.score <= 1.0
    assert not result.degenerate
    eig = np.linalg.eigvalsh(result.covariance)
    assert np.all(eig > 0) and math.sqrt(eig[-1]) < 0.05


def test_wide_window_from_a_far_guess_and_reuse() -> None:
    path = worlds.office_path(5)
    ref, cur, truth = laser_pair(sensors.HOKUYO_URG, path[0], path[3], seed=7)
    matcher = CorrelativeMatcher(ref)
    far = truth @ SE2(0.4, -0.35, math.radians(15.0))
    result = matcher.match(cur, far, window_xy_m=0.5, window_theta_rad=math.radians(20.0))
    dt, dr = pose_errors(truth, result.T_ref_cur)
    assert dt < 0.02 and dr < 0.3, (dt, dr)
    # the default window cannot reach that far: the same matcher finds a worse, edge-of-window pose
    narrow = matcher.match(cur, far)
    assert narrow.details["at_window_edge"] and not narrow.converged
    assert narrow.score < result.score
    assert result.converged


def test_perfect_overlap_scores_near_one_and_offset_scores_low() -> None:
    ref = np.column_stack((np.linspace(-3, 3, 400), np.zeros(400)))
    ref = np.vstack((ref, np.column_stack((np.zeros(300), np.linspace(0.05, 3, 300)))))
    same = correlative_match_points(ref, ref, SE2(0.05, 0.04, 0.02), config=CorrelativeConfig(), ordered=False)
    assert same.score > 0.95
    assert same.T_ref_cur.translation_norm < 0.01
    moved = correlative_match_points(ref, ref + 1.0, SE2.identity(), window_xy_m=0.1, ordered=False)
    assert moved.score < 0.2


def test_a_large_reference_gets_coarser_cells() -> None:
    rng = np.random.default_rng(2)
    # three walls of a 120 m hall: 2 cm cells would need ~36 M of them
    wall = np.column_stack((np.linspace(0.0, 120.0, 3000), np.zeros(3000)))
    ref = np.vstack((wall, wall[:, ::-1], wall + np.array([0.0, 120.0])))
    ref = ref + rng.normal(0.0, 0.005, ref.shape)
    matcher = CorrelativeMatcher(ref, ordered=False)
    assert matcher.resolution_m > 0.02
    assert matcher.field.shape[0] * matcher.field.shape[1] <= 1.2 * CorrelativeConfig().max_table_cells
    truth = SE2(0.1, -0.05, math.radians(1.0))
    result = matcher.match(truth.inverse().apply(ref[::7]), SE2.identity())
    dt, dr = pose_errors(truth, result.T_ref_cur)
    assert dt < 0.03 and dr < 0.1, (dt, dr)


def test_corridor_is_flagged_degenerate() -> None:
    ref, cur, truth = laser_pair(
        sensors.RPLIDAR_A2, SE2(10.0, 0.0, 0.0), SE2(10.2, 0.02, 0.02), world=worlds.corridor()
    )
    result = correlative_match_points(ref, cur, truth @ SE2(0.1, 0.03, 0.02))
    assert result.degenerate
    assert math.sqrt(result.covariance[0, 0]) > 0.1
    assert abs(truth.between(result.T_ref_cur).y) < 0.02


def test_bad_input_raises() -> None:
    ref = np.random.default_rng(0).uniform(size=(40, 2))
    with pytest.raises(MatchError, match="NaN"):
        correlative_match_points(ref, np.full((10, 2), np.nan))
    with pytest.raises(MatchError, match="window"):
        correlative_match_points(ref, ref, window_xy_m=-1.0)
    with pytest.raises(MatchError, match="too large"):
        LikelihoodField(np.array([[0.0, 0.0], [1000.0, 1000.0]]), 0.02, 0.04, 3.0)
    with pytest.raises(ConfigError):
        CorrelativeConfig(resolution_m=0.0)


def test_refinement_goes_below_the_grid() -> None:
    # a noise-free room seen twice, the motion deliberately off the 2 cm / angular grid
    corners = np.array([[-3.0, -2.0], [3.0, -2.0], [3.0, 2.0], [-3.0, 2.0], [-3.0, -2.0]])
    ref = np.vstack(
        [a + np.linspace(0, 1, 300, endpoint=False)[:, None] * (b - a) for a, b in itertools.pairwise(corners)]
    )
    truth = SE2(0.0137, -0.0071, math.radians(0.37))
    cur = truth.inverse().apply(ref[::3])
    grid_only = correlative_match_points(ref, cur, config=CorrelativeConfig(refine_iterations=0))
    refined = correlative_match_points(ref, cur)
    assert refined.details["refine_iterations"] >= 1
    assert pose_errors(truth, refined.T_ref_cur)[0] < 0.002
    assert pose_errors(truth, refined.T_ref_cur)[0] <= pose_errors(truth, grid_only.T_ref_cur)[0] + 1e-4
