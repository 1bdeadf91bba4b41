"""The feature matcher's two sanity checks against a second hypothesis, on the pairs that needed them."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lidarslam.experiments.pairs import reference_relative
from lidarslam.experiments.trapezoid import trapezoid_scans
from lidarslam.geometry import SE2
from lidarslam.scan2d.feature_matcher import FeatureMatcherConfig, match_scans_features


def _trans_err_m(est: SE2, truth: SE2) -> float:
    e = truth.inverse() @ est
    return math.hypot(e.x, e.y)


def test_second_opinion_of_the_points_from_the_guess(shared_data: Path) -> None:
    log = shared_data / "lidar2d" / "radish-corrected" / "csail-corrected.log.gz"
    if not log.exists():
        pytest.skip(f"{log} is absent")
    from lidarslam.io.registry import read_scans

    scans = read_scans(log)[:163]
    truth = reference_relative(scans, 161, 162, "corrected")
    # the benchmark's guess for this pair (seed 0): 4 cm / 1.8 deg off the SLAM-corrected pose
    guess = truth @ SE2(-0.0289, 0.0275, 0.0307)
    # three near-parallel walls: the features slide 40 cm along them, the returns started at the guess stay
    without = match_scans_features(scans[161], scans[162], guess, FeatureMatcherConfig(second_opinion_m=math.inf,
                                   second_opinion_deg=math.inf))  # fmt: skip
    assert _trans_err_m(without.T_ref_cur, truth) > 0.2
    with_check = match_scans_features(scans[161], scans[162], guess)
    assert _trans_err_m(with_check.T_ref_cur, truth) < 0.05
    assert with_check.details["refined_from"] == "initial guess (second opinion)"


def test_a_far_fallback_basin_needs_clearly_more_support() -> None:
    # the trapezoid experiment, seed 3, scan 9 against scan 0: 15 % of the returns overlap, and a grid start
    # of the fallback finds a basin 73 cm away that a few more returns support by chance
    scans = trapezoid_scans(3)
    truth = reference_relative(scans, 0, 9, "ground_truth")
    guess = truth @ SE2(-0.0327, 0.0449, -0.0161)
    cfg = FeatureMatcherConfig()
    loose = match_scans_features(scans[0], scans[9], guess, replace(cfg, fallback_far_gain=1.0))
    assert _trans_err_m(loose.T_ref_cur, truth) > 0.5
    strict = match_scans_features(scans[0], scans[9], guess, cfg)
    assert _trans_err_m(strict.T_ref_cur, truth) < 0.06
    assert np.isfinite(strict.covariance).all()
