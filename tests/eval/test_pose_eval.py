"""Pose error, success test and summaries."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import EvalError
from lidarslam.eval.pose import PoseError, is_success, pose_error, summarize_pose_errors
from lidarslam.geometry import SE2


def test_pose_error_is_residual_in_current_frame() -> None:
    T_ref = SE2(1.0, 2.0, math.radians(90.0))
    T_est = T_ref @ SE2(0.03, -0.04, math.radians(-0.5))
    err = pose_error(T_est, T_ref)
    assert err.trans_m == pytest.approx(0.05, abs=1e-12)
    assert err.rot_deg == pytest.approx(0.5, abs=1e-9)


def test_pose_error_wraps_angles() -> None:
    err = pose_error(SE2(0.0, 0.0, math.radians(179.5)), SE2(0.0, 0.0, math.radians(-179.5)))
    assert err.rot_deg == pytest.approx(1.0, abs=1e-9)


def test_success_gates_are_strict() -> None:
    T = SE2(0.5, 0.1, 0.2)
    assert is_success(T @ SE2(0.049, 0.0, 0.0), T)
    assert not is_success(T @ SE2(0.051, 0.0, 0.0), T)
    assert not is_success(T @ SE2(0.0, 0.0, math.radians(1.01)), T)
    assert is_success(T @ SE2(0.0, 0.0, math.radians(1.01)), T, max_rot_deg=2.0)


def test_summary_statistics() -> None:
    errors = [PoseError(0.01 * k, 0.1 * k) for k in range(1, 11)]  # 0.01..0.10 m, 0.1..1.0 deg
    s = summarize_pose_errors(errors)
    assert s.count == 10
    assert s.median_trans_m == pytest.approx(0.055)
    assert s.p90_trans_m == pytest.approx(np.percentile(np.arange(1, 11) * 0.01, 90))
    assert s.median_rot_deg == pytest.approx(0.55)
    # successes: trans < 0.05 and rot < 1.0 -> k = 1..4
    assert s.success_rate == pytest.approx(0.4)


def test_empty_summary_is_nan_and_bad_input_raises() -> None:
    s = summarize_pose_errors([])
    assert s.count == 0 and math.isnan(s.median_trans_m) and math.isnan(s.success_rate)
    with pytest.raises(EvalError):
        summarize_pose_errors([PoseError(float("nan"), 0.0)])
    with pytest.raises(EvalError):
        summarize_pose_errors([PoseError(0.0, 0.0)], max_trans_m=0.0)
