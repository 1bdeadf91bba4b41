"""The front end weighs a poor scan fit against the odometry it has calibrated (slam2d/frontend.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.geometry import SE2
from lidarslam.scan2d import MatchResult
from lidarslam.slam2d.config import FrontEndConfig, OdometryConfig
from lidarslam.slam2d.frontend import FrontEnd
from lidarslam.slam2d.localmap import PointMap
from lidarslam.slam2d.motion_model import MotionModel

_O = OdometryConfig()
MODEL = MotionModel(_O.base_xy_m, _O.xy_per_m, _O.base_theta_rad, _O.theta_per_m, _O.theta_per_rad)


def _frontend(offset: SE2, score: float, *, fitted: bool, monkeypatch: pytest.MonkeyPatch) -> FrontEnd:
    """A front end one step into a run whose registration returns the prediction moved by ``offset`` (or by
    ``frontend.next_fit``'s, once set)."""
    frontend = FrontEnd(FrontEndConfig(correlative_guess=False), motion_model=MODEL)
    wall = np.column_stack([np.linspace(-5.0, 5.0, 200), np.full(200, 3.0)])
    frontend.set_local_map(PointMap(wall, np.tile([0.0, -1.0], (200, 1))))
    frontend.last_pose, frontend.last_stamp, frontend.last_odom = SE2.identity(), 0.0, SE2.identity()
    frontend.calibration.fitted = fitted

    def register(points: object, initial: SE2, prior: object) -> MatchResult:
        move, fit_score = getattr(frontend, "next_fit", (offset, score))
        return MatchResult(initial @ move, np.eye(3) * 1e-4, 10, True, "test", score=fit_score)

    monkeypatch.setattr(frontend, "_register", register)
    monkeypatch.setattr(frontend, "_fallback", lambda *args: None)
    return frontend


STEP = SE2(1.0, 0.0, 0.0)  # the odometry's step: 1 m ahead in 0.5 s
FAR = SE2(0.0, 0.0, math.radians(10.0))  # 10 deg: ~9 sigmas of a 1 m step's widened heading, ~18 calibrated


def test_a_poor_fit_far_beyond_the_calibrated_odometry_keeps_the_odometry(monkeypatch: pytest.MonkeyPatch) -> None:
    frontend = _frontend(FAR, 0.3, fitted=True, monkeypatch=monkeypatch)
    result = frontend.track(np.zeros((50, 2)), 0.5, STEP)
    assert result.method == "odometry"
    assert result.T_world_scan.between(STEP).translation_norm < 1e-9 and abs(result.T_world_scan.theta) < 1e-9


def test_a_poor_fit_within_the_gate_or_a_confident_one_is_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    near = SE2(0.02, 0.0, math.radians(0.5))
    for offset, score in ((near, 0.3), (FAR, 0.8)):
        frontend = _frontend(offset, score, fitted=True, monkeypatch=monkeypatch)
        result = frontend.track(np.zeros((50, 2)), 0.5, STEP)
        assert result.method == "map", (offset, score)
        assert abs(result.T_world_scan.theta - offset.theta) < 1e-9


def test_before_the_calibration_no_gate_and_a_wider_heading_prior(monkeypatch: pytest.MonkeyPatch) -> None:
    frontend = _frontend(FAR, 0.3, fitted=False, monkeypatch=monkeypatch)
    wide = frontend._odometry_sigmas(STEP)
    assert frontend.track(np.zeros((50, 2)), 0.5, STEP).method == "map"  # the nominal model is no calibration
    frontend.calibration.fitted = True
    calibrated = frontend._odometry_sigmas(STEP)
    assert wide[0] == calibrated[0]
    assert wide[1] == pytest.approx(FrontEndConfig().uncalibrated_theta_scale * calibrated[1])


def test_after_a_confident_fit_off_the_prediction_the_next_fit_is_not_gated(monkeypatch: pytest.MonkeyPatch) -> None:
    frontend = _frontend(FAR, 0.8, fitted=True, monkeypatch=monkeypatch)
    assert frontend.track(np.zeros((50, 2)), 0.5, STEP).method == "map"  # kept 10 deg off the odometry
    frontend.next_fit = (FAR.inverse(), 0.3)  # type: ignore[attr-defined]  # a poor fit that comes back
    back = frontend.track(np.zeros((50, 2)), 1.0, STEP @ STEP)
    assert back.method == "map" and abs(back.T_world_scan.theta) < 1e-9


def _gated_fallback(velocity: np.ndarray, monkeypatch: pytest.MonkeyPatch) -> FrontEnd:
    """A calibrated front end whose registration fits poorly (30 %) near the odometry's straight step, and whose
    correlative retry fits 80 % turned by FAR, beyond the gate; ``velocity``: the tracked motion before."""
    frontend = _frontend(SE2.identity(), 0.3, fitted=True, monkeypatch=monkeypatch)
    frontend.velocity = velocity

    def fallback(points: object, predicted: SE2, window_rad: float, prior: object) -> MatchResult:
        return MatchResult(predicted @ FAR, np.eye(3) * 1e-4, 10, True, "test", score=0.8)

    monkeypatch.setattr(frontend, "_fallback", fallback)
    return frontend


def test_after_a_confident_fit_off_the_prediction_a_poor_fit_moving_on_away_keeps_the_odometry(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # fhw (b), a turn in place: each poor fit 7-9 deg off correct odometry, ungated by the one before it.
    frontend = _frontend(FAR, 0.8, fitted=True, monkeypatch=monkeypatch)
    kept = frontend.track(np.zeros((50, 2)), 0.5, STEP)
    assert kept.method == "map"  # kept 10 deg off the odometry
    frontend.next_fit = (FAR, 0.3)  # type: ignore[attr-defined]  # a poor fit 10 deg further on
    on = frontend.track(np.zeros((50, 2)), 1.0, STEP @ STEP)
    assert on.method == "odometry"
    assert on.T_world_scan.theta == pytest.approx(kept.T_world_scan.theta, abs=1e-9)  # the odometry's step from there


def test_a_confident_fit_beyond_the_gate_replaces_a_poor_one_where_the_motion_goes_on(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The robot was turning 10 deg a step (20 deg/s for 0.5 s) and walking on; the odometry says straight on.
    turning = np.array([2.0, 0.0, 2.0 * FAR.theta])
    result = _gated_fallback(turning, monkeypatch).track(np.zeros((50, 2)), 0.5, STEP)
    assert result.method == "fallback" and abs(result.T_world_scan.theta - FAR.theta) < 1e-9
    # Going straight before, the odometry's straight step is the motion: the turned fit, beyond the gate, is not
    # taken over the poor one within it.
    straight = _gated_fallback(np.array([2.0, 0.0, 0.0]), monkeypatch).track(np.zeros((50, 2)), 0.5, STEP)
    assert straight.method == "map" and abs(straight.T_world_scan.theta) < 1e-9
