"""The motion prior: fusing a registration with a predicted pose by their information."""

from __future__ import annotations

import numpy as np

from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.depth3d.motion import fuse_with_prior, prior_information, se3_exp, se3_log
from lidarslam.eval.trajectory import ate
from lidarslam.geometry.se3 import se3_inverse
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.sim.depth_camera import synthetic_frames
from lidarslam.types.depth import ImuSamples


def test_constrained_directions_keep_the_registration_and_free_ones_follow_the_prior() -> None:
    T_icp = se3_exp(np.array([0.01, -0.02, 0.005, 0.03, -0.01, 0.02]))
    T_pred = se3_exp(np.array([0.012, -0.018, 0.0, 0.0, 0.02, 0.05]))
    # the scene pins rotation about x and y and the translation along x; nothing else
    H = np.diag([1e9, 1e9, 0.0, 1e9, 0.0, 0.0])
    P = np.diag([1e3] * 6)
    xi = se3_log(se3_inverse(T_icp) @ fuse_with_prior(T_icp, H, T_pred, P))
    offset = se3_log(se3_inverse(T_icp) @ T_pred)
    np.testing.assert_allclose(xi[[0, 1, 3]], 0.0, atol=1e-5)  # registration kept
    np.testing.assert_allclose(xi[[2, 4, 5]], offset[[2, 4, 5]], atol=1e-9)  # prior taken


def test_no_prior_information_returns_the_registration_unchanged() -> None:
    T_icp = se3_exp(np.array([0.1, 0.0, 0.0, 0.5, 0.0, 0.0]))
    out = fuse_with_prior(T_icp, np.eye(6), np.eye(4), np.zeros((6, 6)))
    np.testing.assert_array_equal(out, T_icp)


def test_prior_sigmas_grow_with_the_interval() -> None:
    a = prior_information(1 / 60, gyro=True, gyro_sigma_deg_per_s=0.3, translation_sigma_m_per_s2=14.4)
    b = prior_information(2 / 60, gyro=True, gyro_sigma_deg_per_s=0.3, translation_sigma_m_per_s2=14.4)
    np.testing.assert_allclose(b[0, 0], a[0, 0] / 4)  # sigma linear in dt
    np.testing.assert_allclose(b[3, 3], a[3, 3] / 16)  # sigma quadratic in dt
    np.testing.assert_allclose(1 / np.sqrt(a[3, 3]), 0.5 * 14.4 / 3600)
    no_gyro = prior_information(1 / 60, gyro=False, gyro_sigma_deg_per_s=0.3, translation_sigma_m_per_s2=0.0)
    assert not np.any(no_gyro)


def exact_gyro(frames: list) -> ImuSamples:
    """Body rates at 200 Hz from the exact trajectory (camera frame = IMU frame)."""
    stamps = np.array([f.stamp for f in frames])
    t = np.arange(stamps[0], stamps[-1] + 1e-9, 1 / 200)
    rates = []
    for k in range(len(frames) - 1):
        step = se3_log(se3_inverse(frames[k].T_world_camera) @ frames[k + 1].T_world_camera)[:3]
        rates.append(step / (stamps[k + 1] - stamps[k]))
    idx = np.clip(np.searchsorted(stamps, t, side="right") - 1, 0, len(rates) - 1)
    gyro = np.array(rates)[idx]
    return ImuSamples(t, np.zeros_like(gyro), gyro)


def test_mapper_with_an_exact_gyro_tracks_the_sweep() -> None:
    frames = synthetic_frames(30, noise_m=0.004, seed=2)
    mapper = Mapper3D(MapperConfig(), imu=exact_gyro(frames))
    for f in frames:
        mapper.add_frame(f)
    T0 = se3_inverse(frames[0].T_world_camera)
    truth = Trajectory(np.array([f.stamp for f in frames]), np.stack([T0 @ f.T_world_camera for f in frames]))
    assert mapper.stats().lost_frames == 0
    assert ate(mapper.trajectory(), truth).rmse_m < 0.01


def test_inertial_step_integrates_a_known_acceleration_and_cancels_gravity_under_rotation() -> None:
    from scipy.spatial.transform import Rotation

    from lidarslam.depth3d.motion import inertial_step

    t = np.linspace(0.0, 1.0, 201)
    g_world = np.array([0.0, -9.81, 0.0])  # world = IMU frame at t=0
    a_world = np.array([0.5, 0.0, -0.2])
    # a device spinning at 0.8 rad/s about z while accelerating: ROS convention, reading = R^T (a - g)
    omega = np.array([0.0, 0.0, 0.8])
    R_t = Rotation.from_rotvec(np.outer(t, omega)).as_matrix()
    readings = np.einsum("nji,j->ni", R_t, a_world - g_world)
    imu = ImuSamples(t, readings, np.tile(omega, (len(t), 1)))
    v0 = np.array([0.1, 0.0, 0.3])
    step = inertial_step(imu, 0.1, 0.6, R_t[20], v0, R_t[20] @ readings[20] - a_world, accel_sign=1.0,
                         gravity_window_s=1e9)
    assert step is not None
    dt = 0.5
    np.testing.assert_allclose(step.displacement_m, v0 * dt + 0.5 * a_world * dt**2, atol=2e-4)
    np.testing.assert_allclose(step.velocity_m_s, v0 + a_world * dt, atol=2e-4)
    # CoreMotion's sign (reading = -specific force) gives the same step with accel_sign = -1
    flipped = ImuSamples(t, -readings, np.tile(omega, (len(t), 1)))
    same = inertial_step(flipped, 0.1, 0.6, R_t[20], v0, R_t[20] @ readings[20] - a_world, accel_sign=-1.0,
                         gravity_window_s=1e9)
    assert same is not None
    np.testing.assert_allclose(same.displacement_m, step.displacement_m, atol=1e-12)
    assert inertial_step(imu, 0.5, 1.5, np.eye(3), v0, None, accel_sign=1.0, gravity_window_s=2.0) is None


def test_sparse_frames_get_the_prior_inside_gicp_and_still_track_the_sweep() -> None:
    import dataclasses

    frames = synthetic_frames(20, noise_m=0.004, seed=3, rate_hz=10.0)  # 0.1 s apart: above prior_after_s
    T0 = se3_inverse(frames[0].T_world_camera)
    truth = Trajectory(np.array([f.stamp for f in frames]), np.stack([T0 @ f.T_world_camera for f in frames]))
    runs = {}
    for iterations in (0, 5):
        cfg = MapperConfig()
        cfg = dataclasses.replace(cfg, motion=dataclasses.replace(cfg.motion, prior_iterations=iterations))
        mapper = Mapper3D(cfg, imu=exact_gyro(frames))
        for f in frames:
            mapper.add_frame(f)
        assert mapper.stats().lost_frames == 0
        runs[iterations] = mapper.trajectory()
    assert ate(runs[5], truth).rmse_m < 0.01
    assert not np.array_equal(runs[5].poses, runs[0].poses)  # the refinement ran


def test_sparse_frames_with_the_refinement_resume_bitwise_from_a_pickle() -> None:
    import pickle

    frames = synthetic_frames(16, noise_m=0.004, seed=5, rate_hz=10.0)
    imu = exact_gyro(frames)
    straight = Mapper3D(MapperConfig(), imu=imu)
    for f in frames:
        straight.add_frame(f)
    half = Mapper3D(MapperConfig(), imu=imu)
    for f in frames[:8]:
        half.add_frame(f)
    copy = pickle.loads(pickle.dumps(half))
    for f in frames[8:]:
        copy.add_frame(f)
    np.testing.assert_array_equal(copy.trajectory().poses, straight.trajectory().poses)
