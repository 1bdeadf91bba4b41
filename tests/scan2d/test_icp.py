"""Point-to-point ICP: known transforms on simulated scans, trimming, degeneracy, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pair_builders import laser_pair, pose_errors

from lidarslam.errors import ConfigError, MatchError
from lidarslam.geometry import SE2
from lidarslam.scan2d.icp import IcpConfig, IcpMatcher, icp_points, trim_best
from lidarslam.sim import sensors, worlds


def test_exact_correspondences_are_recovered_exactly() -> None:
    rng = np.random.default_rng(3)
    ref = rng.uniform(-5.0, 5.0, size=(300, 2))
    truth = SE2(0.07, -0.05, math.radians(2.0))
    cur = truth.inverse().apply(ref)
    result = icp_points(ref, cur, SE2.identity())
    assert result.converged
    assert result.method == "icp"
    dt, dr = pose_errors(truth, result.T_ref_cur)
    assert dt < 1e-6 and dr < 1e-5
    assert result.score == pytest.approx(1.0)
    assert result.residuals.max() < 1e-6


def test_recovers_a_known_motion_from_a_perturbed_guess() -> None:
    path = worlds.office_path(3)
    ref, cur, truth = laser_pair(sensors.RPLIDAR_A2, path[0], path[2])
    initial = truth @ SE2(0.08, -0.07, math.radians(4.0))
    result = icp_points(ref, cur, initial)
    dt, dr = pose_errors(truth, result.T_ref_cur)
    assert dt < 0.03 and dr < 0.3, (dt, dr)
    assert result.matched_ref.shape == result.matched_cur.shape
    assert result.residuals.shape == (result.matched_cur.shape[0],)
    assert np.all(np.linalg.eigvalsh(result.covariance) > 0)
    assert not result.degenerate


def test_trimming_ignores_outliers() -> None:
    path = worlds.office_path(3)
    ref, cur, truth = laser_pair(sensors.RPLIDAR_A2, path[0], path[1], seed=5)
    rng = np.random.default_rng(9)
    clutter = (
        rng.uniform(-0.5, 0.5, size=(cur.shape[0] // 10, 2)) + cur[rng.integers(0, cur.shape[0], cur.shape[0] // 10)]
    )
    cur_with_clutter = np.vstack((cur, clutter))
    clean = icp_points(ref, cur, truth @ SE2(0.05, 0.05, 0.03))
    cluttered = icp_points(ref, cur_with_clutter, truth @ SE2(0.05, 0.05, 0.03))
    dt, dr = pose_errors(truth, cluttered.T_ref_cur)
    assert dt < 0.03 and dr < 0.3, (dt, dr)
    assert pose_errors(clean.T_ref_cur, cluttered.T_ref_cur)[0] < 0.02


def test_trim_best_keeps_the_smallest_fraction() -> None:
    d = np.arange(100, dtype=float)[::-1]
    keep = trim_best(d, 0.9, 3)
    assert keep.sum() == 90 and d[keep].max() == 89.0
    assert trim_best(np.array([1.0, 2.0]), 0.1, 3).all()


def test_corridor_is_flagged_degenerate() -> None:
    ref, cur, truth = laser_pair(sensors.SICK_LMS, SE2(10.0, 0.0, 0.0), SE2(10.2, 0.02, 0.02), world=worlds.corridor())
    result = icp_points(ref, cur, truth @ SE2(0.1, 0.03, 0.02))
    assert result.degenerate
    # the covariance says the position along the corridor (x) is unknown
    assert math.sqrt(result.covariance[0, 0]) > 0.5
    assert math.sqrt(result.covariance[1, 1]) < 0.05


def test_matcher_reuses_its_tree() -> None:
    path = worlds.office_path(3)
    ref, cur, truth = laser_pair(sensors.SICK_LMS, path[0], path[1])
    matcher = IcpMatcher(ref)
    a = matcher.match(cur, truth)
    b = icp_points(ref, cur, truth)
    assert a.T_ref_cur == b.T_ref_cur


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.zeros((0, 2)), "at least"),
        (np.zeros((20, 3)), "shape"),
        (np.full((20, 2), np.nan), "NaN"),
        (np.ones(20), "shape"),
    ],
)
def test_bad_points_raise(bad: np.ndarray, message: str) -> None:
    good = np.random.default_rng(0).uniform(size=(50, 2))
    with pytest.raises(MatchError, match=message):
        icp_points(good, bad)
    with pytest.raises(MatchError, match=message):
        icp_points(bad, good)


def test_bad_config_raises() -> None:
    with pytest.raises(ConfigError):
        IcpConfig(trim_fraction=0.0)
    with pytest.raises(ConfigError):
        IcpConfig(min_correspondence_m=2.0, max_correspondence_m=1.0)


def test_no_overlap_does_not_converge() -> None:
    ref = np.random.default_rng(1).uniform(0.0, 1.0, size=(50, 2))
    cur = ref + 100.0
    result = icp_points(ref, cur)
    assert not result.converged
    assert result.score == 0.0
