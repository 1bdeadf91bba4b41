"""The constant-velocity prior of a mapper without an IMU: its sigmas, the degenerate directions it may be
restricted to, its warm-up and residual scaling, and that it leaves a run with an IMU exactly as it was."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_motion_prior import exact_gyro

from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.depth3d.motion import constant_velocity_information, prior_information
from lidarslam.depth3d.registration import RegistrationResult
from lidarslam.eval.trajectory import ate
from lidarslam.geometry.se3 import se3_inverse
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.sim.depth_camera import synthetic_frames


def cv_off() -> MapperConfig:
    c = MapperConfig()
    return dataclasses.replace(c, motion=dataclasses.replace(c.motion, cv_accel_sigma_m_per_s2=0.0,
                                                             cv_angular_accel_sigma_rad_per_s2=0.0))


def test_sigmas_follow_the_stale_velocity_and_the_step() -> None:
    P = constant_velocity_information(0.1, 0.1, accel_sigma_m_per_s2=2.0, angular_accel_sigma_rad_per_s2=3.0)
    np.testing.assert_allclose(1 / np.sqrt(np.diag(P)[3:]), 2.0 * 0.1 * (0.05 + 0.1))
    np.testing.assert_allclose(1 / np.sqrt(np.diag(P)[:3]), 3.0 * 0.1 * (0.05 + 0.1))
    off = constant_velocity_information(0.1, 0.1, accel_sigma_m_per_s2=0.0, angular_accel_sigma_rad_per_s2=1.0)
    assert not np.any(off[3:, 3:]) and np.all(np.diag(off)[:3] > 0)


def test_no_constant_velocity_prior_before_the_warm_up_and_none_added_to_an_imu_prior() -> None:
    frames = synthetic_frames(14, noise_m=0.002, seed=2)
    mapper = Mapper3D(MapperConfig())
    warm = mapper.config.motion.cv_warmup_s
    dt = frames[1].stamp - frames[0].stamp
    for f in frames:
        mapper.add_frame(f)
        P = mapper._prior_info(dt, gyro=False, accel=False)
        assert np.any(P) == (mapper.velocity_age_s >= warm)
    assert mapper.velocity_age_s >= warm
    # with the gyro's rotation and the inertial translation the prior is exactly the IMU's
    c = mapper.config.motion
    imu = prior_information(dt, gyro=True, gyro_sigma_deg_per_s=c.gyro_sigma_deg_per_s,
                            translation_sigma_m_per_s2=c.accel_sigma_m_per_s2)
    np.testing.assert_array_equal(mapper._prior_info(dt, gyro=True, accel=True), imu)
    gyro_only = mapper._prior_info(dt, gyro=True, accel=False)  # the translation from the constant velocity
    np.testing.assert_array_equal(gyro_only[:3, :3], imu[:3, :3])
    assert np.all(np.diag(gyro_only)[3:] > 0)


def test_a_registration_that_matches_worse_leans_more_on_the_prior() -> None:
    mapper = Mapper3D(MapperConfig())
    mapper.velocity_age_s = 1.0
    H = np.eye(6) * 1e5
    tight = RegistrationResult(np.eye(4), 1.0, 5, True, "small-gicp", H, cost=1.0, inliers=1000)
    loose = dataclasses.replace(tight, cost=2.0)
    P_tight = mapper._prior_info(1 / 30, gyro=False, accel=False, free=tight)
    np.testing.assert_allclose(mapper._prior_info(1 / 30, gyro=False, accel=False, free=loose), 2 * P_tight)


@pytest.mark.parametrize("rate_hz", [30.0, 10.0])
def test_the_sweep_without_an_imu_is_tracked_with_the_prior_acting(rate_hz: float) -> None:
    frames = synthetic_frames(30 if rate_hz > 20 else 16, noise_m=0.003, seed=4, rate_hz=rate_hz)
    T0 = se3_inverse(frames[0].T_world_camera)
    truth = Trajectory(np.array([f.stamp for f in frames]), np.stack([T0 @ f.T_world_camera for f in frames]))
    runs = {}
    for name, cfg in (("cv", MapperConfig()), ("off", cv_off())):
        mapper = Mapper3D(cfg)
        for f in frames:
            mapper.add_frame(f)
        assert mapper.stats().lost_frames == 0
        runs[name] = mapper.trajectory()
    assert ate(runs["cv"], truth).rmse_m < 0.015
    assert not np.array_equal(runs["cv"].poses, runs["off"].poses)  # the prior acted


def test_an_exact_gyro_run_is_unchanged_by_the_constant_velocity_sigmas() -> None:
    frames = synthetic_frames(16, noise_m=0.004, seed=5, rate_hz=10.0)
    poses = []
    for cfg in (MapperConfig(), cv_off()):
        mapper = Mapper3D(cfg, imu=exact_gyro(frames))
        for f in frames:
            mapper.add_frame(f)
        poses.append(mapper.trajectory().poses)
    np.testing.assert_array_equal(poses[0], poses[1])


def test_a_sparse_run_without_an_imu_resumes_bitwise_from_a_pickle() -> None:
    import pickle

    frames = synthetic_frames(14, noise_m=0.004, seed=6, rate_hz=10.0)  # the prior-inside refinement runs
    straight = Mapper3D(MapperConfig())
    for f in frames:
        straight.add_frame(f)
    half = Mapper3D(MapperConfig())
    for f in frames[:7]:
        half.add_frame(f)
    copy = pickle.loads(pickle.dumps(half))
    assert copy.velocity_age_s == half.velocity_age_s >= half.config.motion.cv_warmup_s
    for f in frames[7:]:
        copy.add_frame(f)
    np.testing.assert_array_equal(copy.trajectory().poses, straight.trajectory().poses)
