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

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation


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
