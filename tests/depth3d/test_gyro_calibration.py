"""The gyro checked against the depth: preintegration, the fit of bias and camera-IMU rotation, the mapper's use."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from lidarslam.depth3d.config import GyroCalibrationConfig, MapperConfig
from lidarslam.depth3d.gyro_calibration import fit_gyro, preintegrate
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.eval.trajectory import ate
from lidarslam.geometry.se3 import se3_inverse
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.sim.depth_camera import sweep_imu, synthetic_frames
from lidarslam.types.depth import ImuSamples


def _imu(rates: np.ndarray, hz: float = 200.0) -> ImuSamples:
    t = np.arange(len(rates)) / hz
    return ImuSamples(t, np.zeros((len(t), 3)), rates)


def test_preintegration_of_a_constant_rate_and_its_bias_jacobian() -> None:
    rng = np.random.default_rng(0)
    rates = np.tile([0.3, -0.5, 0.8], (201, 1)) + rng.normal(0, 0.05, (201, 3))
    R, J = preintegrate(_imu(rates), 0.0, 1.0)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    bias = np.radians([2.0, -1.0, 3.0])
    R_b, _ = preintegrate(_imu(rates - bias), 0.0, 1.0)
    first_order = R @ Rotation.from_rotvec(J @ bias).as_matrix()
    exact_change = np.degrees(Rotation.from_matrix(R.T @ R_b).magnitude())
    assert exact_change > 3.0  # the bias matters ...
    assert np.degrees(Rotation.from_matrix(first_order.T @ R_b).magnitude()) < 0.01  # ... and J says how
    assert preintegrate(_imu(rates), 0.5, 1.5) is None  # past the samples


def _windows(R_true: np.ndarray, bias: np.ndarray, n: int, noise_deg: float, seed: int = 1):
    """n windows of 0.5 s: random turns about every axis seen by the depth (with noise) and by a gyro whose axes are
    R_true^T of the camera's and which reads ``bias`` too."""
    rng = np.random.default_rng(seed)
    camera, imu, jac = [], [], []
    for _ in range(n):
        rate = rng.normal(0, 0.6, 3)  # rad/s in the camera's axes
        rates = np.tile(R_true.T @ rate, (101, 1)) + bias
        R_i, J = preintegrate(_imu(rates), 0.0, 0.5)
        dR_c = Rotation.from_rotvec(rate * 0.5).as_matrix()
        noise = Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg), 3)).as_matrix()
        camera.append(dR_c @ noise)
        imu.append(R_i)
        jac.append(J)
    return np.array(camera), np.array(imu), np.array(jac), np.full(n, 0.5)


def test_the_fit_finds_a_wrong_declared_rotation_and_a_bias() -> None:
    R_off = Rotation.from_rotvec(np.radians([4.0, -8.0, 6.0])).as_matrix()
    bias = np.radians([1.5, -2.0, 0.5])
    cfg = GyroCalibrationConfig()
    fit = fit_gyro(*_windows(R_off, bias, 40, 0.4), np.eye(3), cfg, 0.3)
    assert fit.applied
    R_fit = Rotation.from_rotvec(fit.rotvec).as_matrix()
    assert np.degrees(Rotation.from_matrix(R_fit.T @ R_off).magnitude()) < 1.5
    assert np.degrees(np.linalg.norm(fit.bias - bias)) < 0.3
    assert fit.residual_after_deg < fit.residual_before_deg


def test_an_axis_mix_up_is_found_beyond_the_fine_fits_prior() -> None:
    """A reader that swapped two axes (90 degrees about z): far outside the declared rotation's 5 degree prior, found
    among the 24 axis conventions, then fitted finely."""
    R_off = Rotation.from_rotvec(np.radians([1.0, -2.0, 90.0])).as_matrix()
    fit = fit_gyro(*_windows(R_off, np.zeros(3), 6, 0.4), np.eye(3), GyroCalibrationConfig(), 0.3)
    assert fit.applied
    R_fit = Rotation.from_rotvec(fit.rotvec).as_matrix()
    assert np.degrees(Rotation.from_matrix(R_fit.T @ R_off).magnitude()) < 2.0


def test_a_declared_calibration_that_holds_is_kept() -> None:
    fit = fit_gyro(*_windows(np.eye(3), np.zeros(3), 40, 0.4), np.eye(3), GyroCalibrationConfig(), 0.3)
    assert not fit.applied
    assert np.degrees(np.linalg.norm(fit.bias)) < 0.3


def test_a_turn_about_one_axis_leaves_the_rotation_about_it_unapplied() -> None:
    """Panning only about the camera's y: a declared rotation off about y changes no prediction: nothing applied."""
    rng = np.random.default_rng(3)
    R_off = Rotation.from_rotvec(np.radians([0.0, 20.0, 0.0])).as_matrix()
    camera, imu, jac = [], [], []
    for _ in range(30):
        rate = np.array([0.0, rng.normal(0, 0.6), 0.0])
        R_i, J = preintegrate(_imu(np.tile(R_off.T @ rate, (101, 1))), 0.0, 0.5)
        camera.append(Rotation.from_rotvec(rate * 0.5 + rng.normal(0, np.radians(0.3), 3)).as_matrix())
        imu.append(R_i)
        jac.append(J)
    fit = fit_gyro(np.array(camera), np.array(imu), np.array(jac), np.full(30, 0.5), np.eye(3),
                   GyroCalibrationConfig(), 0.3)
    assert not fit.applied


def _truth(frames) -> Trajectory:
    T0 = se3_inverse(frames[0].T_world_camera)
    return Trajectory(np.array([f.stamp for f in frames]), np.stack([T0 @ f.T_world_camera for f in frames]))


def _run(frames, imu: ImuSamples, enabled: bool) -> Mapper3D:
    cfg = MapperConfig()
    cfg = dataclasses.replace(cfg, motion=dataclasses.replace(
        cfg.motion, gyro_calibration=dataclasses.replace(cfg.motion.gyro_calibration, enabled=enabled)))
    mapper = Mapper3D(cfg, imu=imu)
    for f in frames:
        mapper.add_frame(f)
    return mapper


def test_the_mapper_takes_a_biased_gyro_off_and_keeps_an_exact_one_to_the_bit() -> None:
    frames = synthetic_frames(150, noise_m=0.004, seed=2)
    exact = sweep_imu(frames, rate_hz=200.0)
    kept = _run(frames, exact, True)
    assert kept.gyro_calibrator.fit is not None and not kept.gyro_calibrator.fit.applied
    uncalibrated = _run(frames, exact, False)
    assert np.array_equal(kept.trajectory().poses, uncalibrated.trajectory().poses)

    bias = np.radians([3.0, -4.0, 2.0])  # deg/s, raw rates
    biased = ImuSamples(exact.stamps, exact.accel, exact.gyro + bias, exact.R_camera_imu)
    calibrated = _run(frames, biased, True)
    fit = calibrated.gyro_calibrator.fit
    assert fit is not None and fit.applied
    assert np.degrees(np.linalg.norm(fit.bias - bias)) < 1.0
    uncal = _run(frames, biased, False)
    # the first 1.5 s (before the first fit) ride on the biased gyro; after it the path turns as the truth does
    late = range(len(frames) // 2, len(frames) - 15)
    assert _turn_error_deg(calibrated, frames, late) < 0.3 * _turn_error_deg(uncal, frames, late)
    assert ate(calibrated.trajectory(), _truth(frames)).rmse_m < ate(uncal.trajectory(), _truth(frames)).rmse_m


def _turn_error_deg(mapper: Mapper3D, frames, frame_range, gap: int = 15) -> float:
    """The median angle between the mapper's and the truth's rotation over ``gap`` frames."""
    poses, truth = mapper.trajectory().poses, _truth(frames).poses
    errors = [Rotation.from_matrix((poses[k][:3, :3].T @ poses[k + gap][:3, :3]).T
                                   @ truth[k][:3, :3].T @ truth[k + gap][:3, :3]).magnitude() for k in frame_range]
    return float(np.degrees(np.median(errors)))


def test_the_run_metrics_say_what_was_recalibrated() -> None:
    import json

    from lidarslam.depth3d.pipeline import run_capture
    from lidarslam.experiments.depth_run import evaluate_run
    from lidarslam.types.depth import Capture

    frames = synthetic_frames(60, noise_m=0.004, seed=2)
    exact = sweep_imu(frames, rate_hz=200.0)
    biased = ImuSamples(exact.stamps, exact.accel, exact.gyro + np.radians([3.0, -4.0, 2.0]), exact.R_camera_imu)
    capture = Capture("sweep", frames, _truth(frames), biased, "synthetic", ())
    metrics = evaluate_run(run_capture(capture, MapperConfig(), max_samples=2), capture)
    gyro = json.loads(json.dumps(metrics))["gyro_calibration"]
    assert gyro["bias_applied"] and 3.0 < gyro["bias_deg_s"] < 7.5


def test_a_mapper_calibrating_its_gyro_resumes_bitwise_from_a_pickle() -> None:
    import pickle

    frames = synthetic_frames(90, noise_m=0.004, seed=2)
    exact = sweep_imu(frames, rate_hz=200.0)
    biased = ImuSamples(exact.stamps, exact.accel, exact.gyro + np.radians([3.0, -4.0, 2.0]), exact.R_camera_imu)
    straight = _run(frames, biased, True)
    first = Mapper3D(MapperConfig(), imu=biased)
    for f in frames[:60]:
        first.add_frame(f)
    assert first.gyro_calibrator.fit is not None and first.gyro_calibrator.fit.applied  # resumed mid-calibration
    resumed = pickle.loads(pickle.dumps(first))
    for f in frames[60:]:
        resumed.add_frame(f)
    assert np.array_equal(resumed.trajectory().poses, straight.trajectory().poses)
