"""A frame whose free GICP is not trusted gets GICP with the motion prior inside, from the prediction."""

from __future__ import annotations

import dataclasses

import numpy as np
from test_motion_prior import exact_gyro

from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.geometry.se3 import rotation_angle, se3_inverse
from lidarslam.sim.depth_camera import synthetic_frames
from lidarslam.types.depth import DepthFrame


def tracked(frames: list[DepthFrame], n: int, config: MapperConfig | None = None) -> Mapper3D:
    mapper = Mapper3D(config or MapperConfig(), imu=exact_gyro(frames))
    for f in frames[:n]:
        mapper.add_frame(f)
    assert mapper.stats().lost_frames == 0
    return mapper


def test_the_rescue_from_the_prediction_lands_on_the_true_pose_and_matches_the_frame() -> None:
    frames = synthetic_frames(14, noise_m=0.004, seed=7, rate_hz=10.0)  # 0.1 s apart: the prior applies
    mapper = tracked(frames, 10)
    f = frames[10]
    source = mapper._preprocess(f)
    T_pred, gyro, inertial = mapper._predict(f.stamp)
    rescue = mapper._rescue_with_prior(source, T_pred, f.stamp, gyro=gyro, accel=inertial is not None)
    assert rescue is not None
    truth = se3_inverse(frames[0].T_world_camera) @ f.T_world_camera
    err = se3_inverse(truth) @ rescue.T_target_source
    assert np.linalg.norm(err[:3, 3]) < 0.01 and np.degrees(rotation_angle(err[:3, :3])) < 0.5
    assert rescue.fitness > 0.6  # the rest of the view is new to the map
    assert mapper._trusted(rescue, T_pred)


def test_the_rescue_does_not_apply_without_a_prior_or_when_switched_off() -> None:
    frames = synthetic_frames(12, noise_m=0.004, seed=7, rate_hz=10.0)
    off = dataclasses.replace(MapperConfig().tracking, prior_rescue_iterations=0)
    mapper = tracked(frames, 10, dataclasses.replace(MapperConfig(), tracking=off))
    f = frames[10]
    T_pred, gyro, _ = mapper._predict(f.stamp)
    assert gyro
    assert mapper._rescue_with_prior(mapper._preprocess(f), T_pred, f.stamp, gyro=gyro, accel=False) is None
    cv_off = dataclasses.replace(MapperConfig().motion, cv_accel_sigma_m_per_s2=0.0,
                                 cv_angular_accel_sigma_rad_per_s2=0.0)
    no_imu = Mapper3D(dataclasses.replace(MapperConfig(), motion=cv_off))
    for f in frames[:10]:
        no_imu.add_frame(f)
    T_pred, gyro, _ = no_imu._predict(frames[10].stamp)
    assert not gyro
    assert no_imu._rescue_with_prior(no_imu._preprocess(frames[10]), T_pred, frames[10].stamp, gyro=gyro,
                                     accel=False) is None


def test_without_an_imu_the_rescue_runs_on_the_constant_velocity_prior() -> None:
    frames = synthetic_frames(12, noise_m=0.004, seed=7, rate_hz=10.0)
    mapper = Mapper3D(MapperConfig())  # no IMU: the prior is the constant velocity, after its warm-up
    for f in frames[:10]:
        mapper.add_frame(f)
    assert mapper.velocity_age_s >= mapper.config.motion.cv_warmup_s
    f = frames[10]
    T_pred, gyro, inertial = mapper._predict(f.stamp)
    assert not gyro and inertial is None
    rescue = mapper._rescue_with_prior(mapper._preprocess(f), T_pred, f.stamp, gyro=False, accel=False)
    assert rescue is not None
    truth = se3_inverse(frames[0].T_world_camera) @ f.T_world_camera
    err = se3_inverse(truth) @ rescue.T_target_source
    assert np.linalg.norm(err[:3, 3]) < 0.02 and np.degrees(rotation_angle(err[:3, :3])) < 1.0
    assert mapper._trusted(rescue, T_pred)


def test_frames_that_match_nothing_stay_lost_with_the_prior_and_then_restart() -> None:
    frames = synthetic_frames(16, noise_m=0.004, seed=8, rate_hz=10.0)
    mapper = tracked(frames, 10)
    limit = mapper.config.tracking.restart_after_lost
    rng = np.random.default_rng(4)
    before = len(mapper.keyframes)
    for k in range(limit + 1):  # depth that matches nothing in the map
        f = frames[10 + k]
        source = mapper._preprocess(DepthFrame(rng.uniform(0.5, 3.0, f.depth.shape).astype(np.float32), f.K,
                                               f.stamp, f.index))
        T_pred, gyro, _ = mapper._predict(f.stamp)
        rescue = mapper._rescue_with_prior(source, T_pred, f.stamp, gyro=gyro, accel=False)
        assert rescue is not None and rescue.fitness < mapper.config.tracking.min_fitness
        mapper.add_frame(DepthFrame(rng.uniform(0.5, 3.0, f.depth.shape).astype(np.float32), f.K, f.stamp,
                                    f.index))
    stats = mapper.stats()
    assert stats.lost_frames == limit and stats.restarted_frames == 1 and stats.relocalized_frames == 0
    assert mapper.prior_rescued == 0
    assert len(mapper.keyframes) == before + 1
