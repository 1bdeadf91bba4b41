"""The odometry motion model and its calibration against matched steps."""

from __future__ import annotations

import math

import numpy as np

from lidarslam.geometry import SE2
from lidarslam.slam2d.motion_model import MotionModel, OdometryCalibration, SigmaScale

MODEL = MotionModel(base_xy_m=0.01, xy_per_m=0.02, base_theta_rad=0.004, theta_per_m=0.015, theta_per_rad=0.02)


def _feed(calibration: OdometryCalibration, rng: np.random.Generator, *, scale: float, drift_rad_per_m: float,
          noise_rad: float, steps: int = 300) -> None:  # fmt: skip
    """Steps of a robot driving 0.5 m and turning a little; the odometry scaled and drifting against the match."""
    for _ in range(steps):
        true = SE2(0.5, 0.0, float(rng.normal(0.0, 0.05)))
        odometry = SE2(true.x * scale, true.y * scale, true.theta + drift_rad_per_m * 0.5 * scale)
        dx, dy = rng.normal(0.0, 0.003, 2)
        matched = SE2(true.x + dx, true.y + dy, true.theta + rng.normal(0.0, noise_rad))
        calibration.observe(MODEL, odometry, matched)


def test_learns_the_scale_and_drift_of_uncalibrated_wheels() -> None:
    calibration = OdometryCalibration()
    assert not calibration.fitted
    _feed(calibration, np.random.default_rng(1), scale=1.03, drift_rad_per_m=math.radians(1.5), noise_rad=0.002)
    assert calibration.fitted
    assert abs(calibration.distance_scale - 1 / 1.03) < 0.005
    assert abs(calibration.drift_rad_per_m - math.radians(1.5) / 1.03) < math.radians(0.15)
    # The correction takes the systematic error out of a step.
    corrected = calibration.correct(SE2(1.03, 0.0, math.radians(1.5)))
    assert abs(corrected.x - 1.0) < 0.01 and abs(corrected.theta) < math.radians(0.2)


def test_exact_odometry_is_left_alone_and_trusted_down_to_the_matches_noise() -> None:
    calibration = OdometryCalibration()
    _feed(calibration, np.random.default_rng(2), scale=1.0, drift_rad_per_m=0.0, noise_rad=0.002)
    assert abs(calibration.distance_scale - 1.0) < 1e-3
    assert abs(calibration.drift_rad_per_m) < math.radians(0.05)
    # 0.5 m steps: the model's sigmas are 2 cm / 0.014 rad, the match's scatter 3 mm / 0.002 rad.
    xy, theta = calibration.scales()
    floor = calibration.random.min_scale
    assert floor <= xy < 0.6 and floor <= theta < 0.6


def test_short_steps_never_trust_the_odometry_beyond_the_model() -> None:
    scale = SigmaScale(min_scale=0.1)
    rng = np.random.default_rng(6)
    for _ in range(400):  # 2 cm steps: the model's base sigmas dwarf any error they could show
        true = SE2(0.02, 0.0, 0.0)
        scale.observe(MODEL, true, SE2(0.02 + rng.normal(0.0, 0.001), 0.0, rng.normal(0.0, 0.0005)))
    assert scale.scales() == (1.0, 1.0)


def test_no_scale_until_the_robot_moved() -> None:
    scale = SigmaScale(min_scale=0.1)
    for _ in range(50):
        scale.observe(MODEL, SE2.identity(), SE2(0.001, 0.0, 0.0005))  # standing still, the match jittering
    assert scale.scales() == (1.0, 1.0)


def test_noisy_odometry_is_trusted_less_without_inventing_a_drift() -> None:
    calibration = OdometryCalibration()
    _feed(calibration, np.random.default_rng(3), scale=1.0, drift_rad_per_m=0.0, noise_rad=0.05)
    _, heading_scale = calibration.scales()
    assert heading_scale > 2.0  # 0.05 rad of scatter per step against a model of ~0.015 rad
    assert abs(calibration.drift_rad_per_m) < math.radians(0.5)


def test_the_calibration_forgets_beyond_its_window() -> None:
    calibration = OdometryCalibration(window_m=20.0)
    _feed(calibration, np.random.default_rng(4), scale=1.0, drift_rad_per_m=math.radians(3.0), noise_rad=0.002)
    _feed(calibration, np.random.default_rng(5), scale=1.0, drift_rad_per_m=0.0, noise_rad=0.002, steps=60)
    assert sum(s[0] for s in calibration.steps) <= 20.5
    assert abs(calibration.drift_rad_per_m) < math.radians(0.1)


def test_sigmas_grow_with_distance_and_turn() -> None:
    short, long = MODEL.sigmas(SE2(0.1, 0.0, 0.0)), MODEL.sigmas(SE2(2.0, 0.0, 0.0))
    assert long[0] > short[0] and long[1] > short[1]
    assert MODEL.sigmas(SE2(0.1, 0.0, 1.0))[1] > short[1]
    np.testing.assert_allclose(MODEL.information(SE2(1.0, 0.0, 0.2)) @ MODEL.covariance(SE2(1.0, 0.0, 0.2)), np.eye(3))


def test_the_odometrys_jitter_on_short_steps_is_no_distance_scale() -> None:
    def calibrated(chunk_m: float) -> float:
        calibration = OdometryCalibration(chunk_m=chunk_m)
        rng = np.random.default_rng(8)
        for _ in range(1500):  # 5 cm steps; the odometry jitters by 1 cm in any direction (a SLAM-corrected log's)
            true = SE2(0.05, 0.0, 0.0)
            jx, jy = rng.normal(0.0, 0.01, 2)
            odometry = SE2(true.x + jx, true.y + jy, 0.0)
            matched = SE2(true.x + rng.normal(0.0, 0.002), rng.normal(0.0, 0.002), rng.normal(0.0, 0.0005))
            calibration.observe(MODEL, odometry, matched)
        return calibration.run_fit()[0]

    assert abs(calibrated(0.5) - 1.0) < 0.01  # chunks of 0.5 m: the jitter cancels
    assert calibrated(0.0) < 0.97  # step by step it reads as distance the scans do not confirm


def test_wheels_off_by_half_are_corrected_in_full() -> None:
    # hokuyo-urg-mines: the documented encoder gives half the distance the scans show and half their turns (the
    # fit was clipped to 20 % and the map smeared).
    calibration = OdometryCalibration()
    rng = np.random.default_rng(8)
    for _ in range(300):
        true = SE2(0.5, 0.0, float(rng.normal(0.0, 0.3)))
        calibration.observe(MODEL, SE2(0.5 * true.x, 0.0, 0.5 * true.theta), true)
    assert abs(calibration.distance_scale - 2.0) < 0.03
    assert abs(calibration.turn_error - (-1.0)) < 0.05  # the corrected turn: 1 - g = 2 times the logged one
    corrected = calibration.correct(SE2(0.25, 0.0, 0.1))
    assert abs(corrected.x - 0.5) < 0.01 and abs(corrected.theta - 0.2) < 0.01


def test_odometry_far_off_loses_its_weight_within_metres() -> None:
    # 5 cm steps logged as 2.5 cm: before the systematic fit has its chunks (0.5 m of odometry each, ten of them),
    # 2 m of motion shows the error and the prior's sigmas grow.
    calibration = OdometryCalibration()
    for _ in range(90):
        calibration.observe(MODEL, SE2(0.025, 0.0, 0.0), SE2(0.05, 0.0, 0.0))
    assert not calibration.fitted
    xy, _ = calibration.scales()
    assert xy > 1.0


def test_the_sigma_scales_percentile_is_numpys() -> None:
    from lidarslam.slam2d.motion_model import _percentile90

    rng = np.random.default_rng(5)
    for n in [1, 2, 9, 10, 11, 57, 100, 131]:
        z = np.round(rng.exponential(size=(2, n)), 2)
        np.testing.assert_array_equal(_percentile90(z), np.percentile(z, 90, axis=1))


def _loops(rng: np.random.Generator, *, noise: float, count: int, steps: int = 40) -> list:
    """Loops of ``steps`` odometry steps (0.5 m, small turns) whose misclosure is ``noise`` times MODEL's own,
    each closed exactly up to a closure sigma of 5 mm / 0.05 degrees."""
    from lidarslam.slam2d.motion_model import ClosedLoop

    closure = np.diag([0.005**2, 0.005**2, math.radians(0.05) ** 2])
    out = []
    for _ in range(count):
        odometry, truth = [], SE2.identity()
        for _ in range(steps):
            step = SE2(0.5, 0.0, float(rng.normal(0.0, 0.1)))
            sxy, sth = MODEL.sigmas(step)
            error = rng.normal(0.0, 1.0, 3) * noise * np.array([sxy, sxy, sth])
            noisy = SE2(step.x + error[0], step.y + error[1], step.theta + error[2])
            truth = truth @ step
            odometry.append((noisy, None))
        out.append(ClosedLoop(odometry, truth, closure))
    return out


def test_loops_tell_how_far_the_odometry_strays() -> None:
    from lidarslam.slam2d.motion_model import loop_scales

    rng = np.random.default_rng(11)
    for noise in (0.05, 0.3, 2.0):
        scales = loop_scales(_loops(rng, noise=noise, count=30), MODEL)
        assert scales is not None and scales[1] is not None
        assert noise / 1.6 < scales[1] < noise * 1.6  # the heading's factor, from 30 loops
        assert scales[0] is None or scales[0] < noise * 1.6  # the slips hide behind the heading's error


def test_too_few_loops_tell_nothing_and_one_false_closure_moves_little() -> None:
    from lidarslam.slam2d.motion_model import ClosedLoop, loop_scales

    rng = np.random.default_rng(12)
    assert loop_scales(_loops(rng, noise=0.3, count=4), MODEL, min_loops=5) is None
    loops = _loops(rng, noise=0.3, count=20)
    honest = loop_scales(loops, MODEL)
    wrong = ClosedLoop(loops[0].steps, loops[0].measured @ SE2(3.0, -2.0, 0.5), loops[0].covariance)
    fooled = loop_scales([*loops, wrong], MODEL)
    assert honest is not None and fooled is not None and honest[1] is not None and fooled[1] is not None
    assert abs(fooled[1] - honest[1]) < 0.2 * honest[1]


def test_a_bridged_gap_counts_with_its_own_covariance() -> None:
    from lidarslam.slam2d.motion_model import ClosedLoop, loop_scales

    rng = np.random.default_rng(13)
    loops = _loops(rng, noise=0.3, count=20)
    # a gap bridged by a step of the scans, off by 10 cm / 1 degree and saying so: the factor does not move
    gap = np.diag([0.1**2, 0.1**2, math.radians(1.0) ** 2])
    bridged = [ClosedLoop([*lp.steps[:-1], (lp.steps[-1][0] @ SE2(0.1, 0.0, math.radians(1.0)), gap)], lp.measured,
                          lp.covariance) for lp in loops]  # fmt: skip
    a, b = loop_scales(loops, MODEL), loop_scales(bridged, MODEL)
    assert a is not None and b is not None and a[1] is not None and b[1] is not None
    assert 0.6 * a[1] < b[1] < 1.6 * a[1]


def test_the_chains_covariance_is_the_step_by_step_propagation() -> None:
    """motion_model._chain's one-pass sum against propagating Ad(step^-1) C Ad(step^-1)^T + Q step by step."""
    from lidarslam.slam2d.motion_model import ClosedLoop, _chain

    def adjoint(T: SE2) -> np.ndarray:
        c, s = math.cos(T.theta), math.sin(T.theta)
        return np.array([[c, -s, T.y], [s, c, -T.x], [0.0, 0.0, 1.0]])

    rng = np.random.default_rng(14)
    steps = [(SE2(*(rng.normal(size=3) * [0.5, 0.1, 0.3])), np.diag([1e-3, 2e-3, 1e-4]) if k % 7 == 3 else None)
             for k in range(60)]  # fmt: skip
    loop = ClosedLoop(steps, SE2(1.0, 2.0, 0.3), np.diag([1e-4, 1e-4, 1e-6]))
    c_xy, c_th, c_own, T = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), SE2.identity()
    for step, own in steps:
        Ad = adjoint(step.inverse())
        c_xy, c_th, c_own = Ad @ c_xy @ Ad.T, Ad @ c_th @ Ad.T, Ad @ c_own @ Ad.T
        if own is None:
            sxy, sth = MODEL.sigmas(step)
            c_xy, c_th = c_xy + np.diag([sxy**2, sxy**2, 0.0]), c_th + np.diag([0.0, 0.0, sth**2])
        else:
            c_own = c_own + own
        T = T @ step
    e = T.between(loop.measured)
    got = _chain(loop, MODEL)
    np.testing.assert_allclose(got[0], [e.x, e.y, e.theta], atol=1e-9)
    for a, b in zip(got[1:], (c_xy, c_th, c_own + loop.covariance), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
