"""Tracking one frame: the motion prediction, the prediction's information, its fusion with the registration,
GICP with the prior inside, the trust check and the re-localisation of :class:`lidarslam.depth3d.mapper.Mapper3D`.

The prediction coasts from the last tracked frame with the averaged body velocity (constant velocity), the gyro's
rotation and the accelerometer's displacement; registration and prediction are then weighed by their information
(:mod:`lidarslam.depth3d.motion`). Plain functions over the mapper's state, which stays on the mapper (it pickles).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d.config import MotionConfig, TrackingConfig
from lidarslam.depth3d.keyframe import Keyframe, is_rigid
from lidarslam.depth3d.loop_closure import keyframe_target
from lidarslam.depth3d.motion import (
    InertialStep,
    constant_velocity_information,
    fuse_with_prior,
    inertial_step,
    prior_information,
    se3_exp,
    se3_log,
)
from lidarslam.depth3d.prior_gicp import gaussian_source, inlier_fraction, refine_with_prior, target_points
from lidarslam.depth3d.registration import Prepared, Registration, RegistrationResult, orthonormalized
from lidarslam.geometry.se3 import rotation_angle, se3_inverse
from lidarslam.types.depth import ImuSamples


def accel_sign(imu: ImuSamples | None, config: MotionConfig) -> float:
    """The samples' own accelerometer convention (a reader declares its device's), else motion.accel_sign."""
    declared = None if imu is None else imu.accel_sign  # None too for samples pickled before the field
    return float(declared) if declared is not None else config.accel_sign


def predict(config: MotionConfig, imu: ImuSamples | None, T_world_base: NDArray[np.float64], base_stamp: float,
            stamp: float, *, velocity: NDArray[np.float64], v_world: NDArray[np.float64] | None,
            mean_force: NDArray[np.float64] | None) -> tuple[NDArray[np.float64], bool, InertialStep | None]:
    """Coast from the last tracked frame (T_world_base (4, 4) at ``base_stamp`` s) with the averaged body
    velocity (6,) per second, the gyro's rotation and, with ``use_accel``, the accelerometer's displacement
    (from the inertial velocity ``v_world`` (3,) m/s, else the body velocity's, and the mean specific force);
    returns T_world_camera (4, 4) at ``stamp``, whether the rotation came from the gyro, and the inertial step
    (None without one)."""
    c = config
    dt = stamp - base_stamp
    coast = velocity if dt <= c.max_coast_s else np.zeros(6)
    T_step = se3_exp(c.damping * coast * dt)
    gyro = False
    if c.use_gyro and imu is not None:
        R = imu.rotation_between(base_stamp, stamp)
        if R is not None:
            T_step[:3, :3] = R
            gyro = True
    T_pred = orthonormalized(T_world_base @ T_step)
    inertial = None
    if c.use_accel and imu is not None and dt <= c.max_coast_s:
        v0 = v_world if v_world is not None else T_world_base[:3, :3] @ coast[3:]
        inertial = inertial_step(imu, base_stamp, stamp, T_world_base[:3, :3], v0, mean_force,
                                 accel_sign=accel_sign(imu, c), gravity_window_s=c.gravity_window_s)
        if inertial is not None:
            T_pred[:3, 3] = T_world_base[:3, 3] + inertial.displacement_m
    return T_pred, gyro, inertial


def averaged_velocity(config: MotionConfig, velocity: NDArray[np.float64], age_s: float, T_prev: NDArray[np.float64],
                      T: NDArray[np.float64], dt: float, *, lost: bool) -> tuple[NDArray[np.float64], float]:
    """(velocity (6,) per second, seconds averaged into it): an exponential average of the body velocity with
    time constant velocity_window_s, from the pose ``T_prev`` (4, 4) to ``T`` ``dt`` s later; held while lost
    (the prediction coasts from the last tracked frame, at most max_coast_s)."""
    if lost or dt <= 0:
        return velocity, age_s
    alpha = dt / (config.velocity_window_s + dt)
    velocity = (1 - alpha) * velocity + alpha * se3_log(se3_inverse(T_prev) @ T) / dt
    return velocity, age_s + dt if dt <= config.max_coast_s else 0.0


def corrected_velocity(config: MotionConfig, step: InertialStep, T: NDArray[np.float64], T_pred: NDArray[np.float64],
                       dt: float) -> NDArray[np.float64]:
    """The world-frame velocity (3,) m/s after a tracked frame: the dead-reckoned one, corrected by a share
    ``velocity_gain`` of the position innovation per second (an alpha-beta filter on the registration's answer)."""
    innovation = T[:3, 3] - T_pred[:3, 3]
    return step.velocity_m_s + config.velocity_gain * innovation / max(dt, 1e-6)


def prior_info(config: MotionConfig, dt: float, velocity_age_s: float, *, gyro: bool, accel: bool,
               free: RegistrationResult | None = None) -> NDArray[np.float64]:
    """(6, 6) information of the prediction ``dt`` s ahead: the gyro's rotation and the inertial translation
    (:func:`prior_information`); a part the IMU does not give comes from the constant velocity
    (:func:`constant_velocity_information`, once ``cv_warmup_s`` of motion is averaged into it: ``velocity_age_s``);
    against the free registration ``free`` it is scaled by that registration's mean cost per inlier over
    ``cv_reference_cost``."""
    c = config
    P = prior_information(dt, gyro=gyro, gyro_sigma_deg_per_s=c.gyro_sigma_deg_per_s,
                          translation_sigma_m_per_s2=c.accel_sigma_m_per_s2 if accel else 0.0)
    if velocity_age_s < c.cv_warmup_s or dt > c.max_coast_s:
        return P
    cv = constant_velocity_information(dt, c.velocity_window_s, accel_sigma_m_per_s2=0.0 if accel else
                                       c.cv_accel_sigma_m_per_s2, angular_accel_sigma_rad_per_s2=0.0 if gyro
                                       else c.cv_angular_accel_sigma_rad_per_s2)
    if (free is not None and free.hessian is not None and c.cv_reference_cost > 0 and free.cost is not None
            and free.inliers > 0):
        cv = cv * (free.cost / free.inliers / c.cv_reference_cost)
    return P + cv


def fuse_prior(config: MotionConfig, result: RegistrationResult, T_pred: NDArray[np.float64], dt: float,
               velocity_age_s: float, *, gyro: bool, accel: bool) -> NDArray[np.float64]:
    """The registration and the prediction T_pred (4, 4) combined by their information
    (:mod:`lidarslam.depth3d.motion`): the rotation part with a gyro rotation, the translation part with an
    inertial one, a part without an IMU with the constant velocity (:func:`prior_info`; with a fixed sigma it held
    the synthetic sweeps' near-exact registrations to a lagging prediction, 0.06 -> 3.6 cm at 1 m/s²: scaled by
    each registration's residual 0.6 cm, the warm-up 0.63 -> 0.56); the registration alone for a back end without
    a Hessian or after a coast longer than max_coast_s."""
    if result.hessian is None or dt > config.max_coast_s:
        return result.T_target_source
    P = prior_info(config, dt, velocity_age_s, gyro=gyro, accel=accel, free=result)
    return orthonormalized(fuse_with_prior(result.T_target_source, result.hessian, T_pred, P))


def prior_gicp(config: MotionConfig, registration: Registration, target: Prepared | None, source: Prepared,
               T: NDArray[np.float64], T_pred: NDArray[np.float64], dt: float, velocity_age_s: float, *,
               gyro: bool, accel: bool, iterations: int, max_correspondence_m: float, cache: dict[str, Any],
               free: RegistrationResult | None = None) -> tuple[NDArray[np.float64], float] | None:
    """(T_world_camera (4, 4), fitness in [0, 1] at it) after GICP with the prior inside
    (:mod:`lidarslam.depth3d.prior_gicp`) from ``T`` against the local map ``target``; None without a prior (no
    IMU, a coast past max_coast_s, frames at most ``prior_after_s`` apart), for back ends other than small_gicp
    GICP, without iterations. A non-rigid answer returns ``T``. ``cache`` keeps a numpy copy of the map's points
    (key ``target_points``), made once per map."""
    c = config
    if (iterations <= 0 or registration.name != "small-gicp" or target is None or dt > c.max_coast_s
            or dt <= c.prior_after_s):
        return None
    P = prior_info(c, dt, velocity_age_s, gyro=gyro, accel=accel, free=free)
    if not np.any(P):
        return None
    cached = cache.get("target_points")
    if cached is None or cached[0] is not target:
        cached = (target, target_points(target.native[0]))
        cache["target_points"] = cached
    gauss = gaussian_source(source.native[0])
    refined = orthonormalized(refine_with_prior(cached[1], target.native[1], gauss, T, T_pred, P,
                                                max_correspondence_m=max_correspondence_m, iterations=iterations))
    T_out = refined if is_rigid(refined) else T
    return T_out, inlier_fraction(target.native[1], gauss, T_out, max_correspondence_m=max_correspondence_m)


def hold_degenerate(T: NDArray[np.float64], T_pred: NDArray[np.float64], hessian: NDArray[np.float64] | None,
                    ratio: float) -> NDArray[np.float64]:
    """T_world_camera (4, 4) with its translation replaced by the prediction T_pred's (4, 4) along the directions
    the registration does not constrain: eigenvectors of the Hessian's translation block (6, 6 of rotation, then
    translation, right perturbation: camera axes) whose eigenvalue is below ``ratio`` times the largest. This is
    Zhang, Kaess & Singh's solution remapping ("On degeneracy of optimization-based state estimation problems",
    ICRA 2016): in a corridor the depth fixes the position across it and leaves the axis to the motion model.
    Unchanged without a Hessian or with ``ratio`` 0."""
    if hessian is None or ratio <= 0:
        return T
    eigenvalues, vectors = np.linalg.eigh(np.asarray(hessian)[3:, 3:])
    weak = vectors[:, eigenvalues < ratio * eigenvalues[-1]]
    if weak.shape[1] == 0:
        return T
    R = T[:3, :3]
    offset_camera = R.T @ (T_pred[:3, 3] - T[:3, 3])
    held = T.copy()
    held[:3, 3] += R @ (weak @ (weak.T @ offset_camera))
    return held


def trusted(config: TrackingConfig, result: RegistrationResult, T_pred: NDArray[np.float64], *,
            relaxed: bool = False) -> bool:
    """Whether a registration can be taken: rigid, fitness at least ``min_fitness``, and its correction from the
    prediction T_pred (4, 4) within ``max_correction_m`` / ``max_correction_deg`` (twice those, ``relaxed``)."""
    c = config
    delta = se3_inverse(T_pred) @ result.T_target_source
    scale = 2.0 if relaxed else 1.0
    return bool(
        is_rigid(result.T_target_source)
        and result.fitness >= c.min_fitness
        and np.linalg.norm(delta[:3, 3]) <= c.max_correction_m * scale
        and np.degrees(rotation_angle(delta[:3, :3])) <= c.max_correction_deg * scale
    )


def relocalize(config: TrackingConfig, registration: Registration, keyframes: list[Keyframe], source: Prepared,
               T_pred: NDArray[np.float64], target_voxel_m: float) -> RegistrationResult:
    """Against the ``relocalize_keyframes`` keyframes nearest the prediction T_pred (4, 4): a pass with a wide
    correspondence radius, then a normal one, both on the one prepared target. (A wide pass on the cached local map
    was measured as a first attempt: trusted as loosely it cost stray-office-a @10 Hz 4 cm of ATE, trusted as
    tracking is it never passed and only added 90 ms.)"""
    c = config
    positions = np.array([kf.T_world_camera[:3, 3] for kf in keyframes])
    order = np.argsort(np.linalg.norm(positions - T_pred[:3, 3], axis=1), kind="stable")
    target = keyframe_target(registration, keyframes, sorted(int(i) for i in order[: c.relocalize_keyframes]),
                             target_voxel_m)
    wide = registration.align(target, source, T_pred, max_correspondence_m=c.relocalize_correspondence_m)
    return registration.align(target, source, wide.T_target_source)
