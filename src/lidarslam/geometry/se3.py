"""Rigid transforms of space as 4x4 homogeneous matrices (``T_target_source``)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from lidarslam.errors import GeometryError


def se3_matrix(R: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
    """A 4x4 transform from a 3x3 rotation and a translation (3,) in metres."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def se3_inverse(T: ArrayLike) -> NDArray[np.float64]:
    """Inverse of a rigid 4x4 transform."""
    m = np.asarray(T, dtype=np.float64)
    if m.shape != (4, 4):
        raise GeometryError(f"se3_inverse needs a 4x4 matrix, got shape {m.shape}")
    R = m[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ m[:3, 3]
    return out


def transform_points_3d(T: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Apply a 4x4 transform to points ``(N, 3)``."""
    m = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"transform_points_3d needs (N, 3) points, got shape {p.shape}")
    return np.asarray(p @ m[:3, :3].T + m[:3, 3], dtype=np.float64)


def matrix_from_quaternion(t: ArrayLike, q_xyzw: ArrayLike) -> NDArray[np.float64]:
    """A 4x4 transform from a translation and a unit quaternion ordered (qx, qy, qz, qw)."""
    q = np.asarray(q_xyzw, dtype=np.float64).reshape(4)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-9:
        raise GeometryError(f"quaternion {q.tolist()} has no usable norm")
    return se3_matrix(Rotation.from_quat(q / norm).as_matrix(), t)


def quaternion_from_matrix(T: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Translation (3,) and quaternion (qx, qy, qz, qw) of a 4x4 transform."""
    m = np.asarray(T, dtype=np.float64)
    return m[:3, 3].copy(), np.asarray(Rotation.from_matrix(m[:3, :3]).as_quat(), dtype=np.float64)


def quaternions_from_matrices(T: ArrayLike) -> NDArray[np.float64]:
    """(N, 4) quaternions (qx, qy, qz, qw) of (N, 4, 4) transforms, as :func:`quaternion_from_matrix` gives each."""
    m = np.asarray(T, dtype=np.float64)
    if m.shape[0] == 0:
        return np.zeros((0, 4))
    return np.asarray(Rotation.from_matrix(m[:, :3, :3]).as_quat(), dtype=np.float64).reshape(-1, 4)


def rotation_angle(R: ArrayLike) -> float:
    """Angle of a rotation matrix, radians in [0, pi]."""
    m = np.asarray(R, dtype=np.float64)
    return float(np.arccos(np.clip((np.trace(m) - 1.0) / 2.0, -1.0, 1.0)))
