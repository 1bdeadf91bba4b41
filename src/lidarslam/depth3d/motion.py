"""The motion prior of the 3D mapper: SE(3) helpers and the fusion of a registration with a predicted pose.

A registration back end that reports its Gauss-Newton information ``H`` (small_gicp: the 6x6 Hessian of
the GICP cost at its optimum, rotation then translation, right perturbation ``T @ exp(delta)``) leaves the
cost locally quadratic: ``0.5 d^T H d`` around ``T_icp``. A prior ``N(T_pred, P^-1)`` on the same
perturbation (the gyro's rotation, the constant-velocity translation) then gives the maximum a posteriori
pose in one linear step (the information form of a Kalman update, e.g. Barfoot, "State Estimation for
Robotics", 2017, §4.3)::

    d_p = log(T_icp^-1 @ T_pred)        the prior's offset from the registration
    d*  = (H + P)^-1 P d_p              the minimiser of 0.5 d^T H d + 0.5 (d - d_p)^T P (d - d_p)
    T   = T_icp @ exp(d*)

Directions the scene constrains well (large ``H``) keep the registration's answer; directions it barely
constrains (a wall seen head-on leaves the in-plane translation free; a fast turn blurs the rotation)
follow the prior. small_gicp's ``H`` is not in physical units (its covariances are regularised to planes of
unit in-plane and 1e-3 normal variance), so the prior's sigmas are given in the same scale: they were
chosen once, on stray-office-a, and are used unchanged for every capture.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from lidarslam.types.depth import ImuSamples


@dataclass(frozen=True, eq=False)
class InertialStep:
    """A dead-reckoned step: displacement (3,) m and end velocity (3,) m/s in the world frame, and the running
    mean of the world-frame specific force (3,) m/s² (minus gravity)."""

    displacement_m: NDArray[np.float64]
    velocity_m_s: NDArray[np.float64]
    mean_force_world: NDArray[np.float64]


def se3_log(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """(6,) rotation vector (rad) then translation (m); a first-order log, fine for small motions."""
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def se3_exp(xi: NDArray[np.float64]) -> NDArray[np.float64]:
    """The inverse of :func:`se3_log`: (6,) rotation vector then translation to a 4x4."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
    T[:3, 3] = xi[3:]
    return T


def prior_information(dt_s: float, *, gyro: bool, gyro_sigma_deg_per_s: float,
                      translation_sigma_m_per_s2: float) -> NDArray[np.float64]:
    """(6, 6) diagonal information of the predicted pose after ``dt_s`` seconds.

    Rotation (only with a gyro rotation): sigma = ``gyro_sigma_deg_per_s * dt`` (a bias-like error that
    grows with the interval). Translation: the constant-velocity error of an unmodelled acceleration,
    sigma = 0.5 * ``translation_sigma_m_per_s2`` * dt². A sigma of 0 switches that part off.
    """
    info = np.zeros(6)
    if gyro and gyro_sigma_deg_per_s > 0:
        info[:3] = 1.0 / np.radians(gyro_sigma_deg_per_s * dt_s) ** 2
    if translation_sigma_m_per_s2 > 0:
        info[3:] = 1.0 / (0.5 * translation_sigma_m_per_s2 * dt_s**2) ** 2
    return np.diag(info)


def constant_velocity_information(dt_s: float, window_s: float, *, accel_sigma_m_per_s2: float,
                                  angular_accel_sigma_rad_per_s2: float) -> NDArray[np.float64]:
    """(6, 6) diagonal information of a constant-velocity prediction ``dt_s`` seconds ahead (no IMU).

    The velocity is an average over the last ``window_s`` seconds, so an unmodelled acceleration ``a`` leaves it
    about ``a * window_s`` stale, and the step adds ``0.5 a dt²``: sigma = ``a * dt * (0.5 dt + window_s)`` for the
    translation (m, with ``accel_sigma_m_per_s2``) and the rotation (rad, with ``angular_accel_sigma_rad_per_s2``).
    A sigma of 0 switches that part off.
    """
    info = np.zeros(6)
    lever = dt_s * (0.5 * dt_s + window_s)
    if angular_accel_sigma_rad_per_s2 > 0 and lever > 0:
        info[:3] = 1.0 / (angular_accel_sigma_rad_per_s2 * lever) ** 2
    if accel_sigma_m_per_s2 > 0 and lever > 0:
        info[3:] = 1.0 / (accel_sigma_m_per_s2 * lever) ** 2
    return np.diag(info)


def fuse_with_prior(T_icp: NDArray[np.float64], H: NDArray[np.float64], T_pred: NDArray[np.float64],
                    P: NDArray[np.float64]) -> NDArray[np.float64]:
    """The MAP pose (4, 4) of a registration ``T_icp`` with information ``H`` (6, 6) and a prior ``T_pred``
    with information ``P`` (6, 6), both in the right-perturbation coordinates (rotation, translation)."""
    if not np.any(P):
        return T_icp
    d_p = se3_log(np.linalg.inv(T_icp) @ T_pred)
    A = np.asarray(H, dtype=np.float64) + P
    if not np.all(np.isfinite(A)):
        return T_icp
    d_star = np.asarray(np.linalg.solve(A, P @ d_p), dtype=np.float64)
    return np.asarray(np.asarray(T_icp, dtype=np.float64) @ se3_exp(d_star), dtype=np.float64)


def inertial_step(imu: ImuSamples, t0: float, t1: float, R_world_camera0: NDArray[np.float64],
                  v_world: NDArray[np.float64], mean_force_world: NDArray[np.float64] | None, *,
                  accel_sign: float, gravity_window_s: float) -> InertialStep | None:
    """Dead-reckon the camera's position from t0 to t1 with the accelerometer, rotated by the gyro.

    The specific force ``f = accel_sign * reading`` (CoreMotion, hence iPhone captures, reports minus the
    specific force: a device at rest reads gravity pointing down, so ``accel_sign = -1``; an IMU in the
    ROS/Android convention reads +9.81 up, ``accel_sign = 1``) is rotated into the world by the gyro's
    attitude. Gravity is the running mean of the world-frame force over ``gravity_window_s`` (a handheld
    walk's mean acceleration is near zero), so ``a = f_world - mean`` needs no gravity direction nor
    accelerometer bias up front, and a slow attitude error cancels (it rotates both terms alike).
    Returns None when the IMU does not cover [t0, t1].
    """
    samples = imu.interval(t0, t1)
    if samples is None:
        return None
    times, gyro, accel = samples
    Rci = imu.R_camera_imu
    R = np.array(R_world_camera0, dtype=np.float64)
    force = R @ Rci @ (accel_sign * accel[0])
    mean = force.copy() if mean_force_world is None else np.array(mean_force_world, dtype=np.float64)
    v = np.array(v_world, dtype=np.float64)
    dp = np.zeros(3)
    a_prev = force - mean
    for k in range(len(times) - 1):
        h = times[k + 1] - times[k]
        R = R @ Rci @ Rotation.from_rotvec(0.5 * (gyro[k] + gyro[k + 1]) * h).as_matrix() @ Rci.T
        force = R @ Rci @ (accel_sign * accel[k + 1])
        mean += min(1.0, h / gravity_window_s) * (force - mean)
        a = force - mean
        a_mid = 0.5 * (a_prev + a)
        dp += v * h + 0.5 * a_mid * h * h
        v += a_mid * h
        a_prev = a
    return InertialStep(dp, v, mean)
