"""GICP with the motion prior inside the Gauss-Newton loop (a few iterations after small_gicp's answer).

:func:`lidarslam.depth3d.motion.fuse_with_prior` weighs a registration against the prediction with the
registration's Hessian at its own optimum, i.e. with the correspondences of that optimum. Where the scene
constrains the pose weakly (a fast turn, one wall), GICP's optimum can sit centimetres from the truth with
the rotation a degree or two off (the camera centre then moves with the lever arm), and those correspondences
no longer hold at the fused pose. Here the correspondences are searched again at the current estimate and
each step minimises the GICP cost plus the prior's::

    sum_i e_i^T (C_t,i + R C_s,i R^T)^-1 e_i  +  (d - d_p)^T P (d - d_p),   e_i = t_i - T s_i

in small_gicp's right perturbation ``T @ exp(d)`` (rotation, translation) and with its plane-regularised
covariances, so ``P`` (:func:`lidarslam.depth3d.motion.prior_information`) has the meaning it has in the
fusion. Numpy and small_gicp's KD-tree only; deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d.motion import se3_exp, se3_log


@dataclass(frozen=True, eq=False)
class GaussianCloud:
    """Points (N, 3) metres and their covariances (N, 3, 3) m² as numpy arrays, plus an optional KD-tree with
    ``batch_nearest_neighbor_search`` (small_gicp's) for a target."""

    points: NDArray[np.float64]
    covs: NDArray[np.float64]
    tree: Any = None


def gaussian_cloud(native_cloud: Any, tree: Any = None) -> GaussianCloud:
    """Copy a small_gicp PointCloud's points and covariances out once (a target serves many frames)."""
    pts = np.ascontiguousarray(np.asarray(native_cloud.points())[:, :3], dtype=np.float64)
    covs = np.ascontiguousarray(np.asarray(native_cloud.covs())[:, :3, :3], dtype=np.float64)
    return GaussianCloud(pts, covs, tree)


def _skew(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    out = np.zeros((*v.shape, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


def refine_with_prior(target: GaussianCloud, source: GaussianCloud, T_init: NDArray[np.float64],
                      T_prior: NDArray[np.float64], P: NDArray[np.float64], *, max_correspondence_m: float,
                      iterations: int, epsilon: float = 1e-4) -> NDArray[np.float64]:
    """T_target_source (4, 4) after at most ``iterations`` Gauss-Newton steps of GICP plus the prior
    ``N(T_prior, P^-1)`` (P (6, 6), rotation then translation), from ``T_init``; stops once a step is below
    ``epsilon`` (rad and m). Fewer than 6 correspondences leave the pose where it is."""
    T = np.array(T_init, dtype=np.float64)
    for _ in range(iterations):
        R, t = T[:3, :3], T[:3, 3]
        moved = source.points @ R.T + t
        idx, d2 = target.tree.batch_nearest_neighbor_search(moved)
        idx, d2 = np.asarray(idx), np.asarray(d2)
        ok = (idx >= 0) & (d2 < max_correspondence_m**2)
        if int(ok.sum()) < 6:
            break
        i = idx[ok]
        e = target.points[i] - moved[ok]
        info = np.linalg.inv(target.covs[i] + R @ source.covs[ok] @ R.T)
        J = np.empty((len(i), 3, 6))
        J[:, :, :3] = R @ _skew(source.points[ok])
        J[:, :, 3:] = -R
        JtM = np.matmul(J.transpose(0, 2, 1), info)  # (n, 6, 3)
        H = np.tensordot(JtM, J, axes=([0, 2], [0, 1]))
        b = np.matmul(JtM, e[:, :, None]).sum(axis=0)[:, 0]
        d_p = se3_log(np.linalg.inv(T) @ T_prior)
        step = np.linalg.solve(H + P, P @ d_p - b)
        if not np.all(np.isfinite(step)):
            break
        T = T @ se3_exp(step)
        if np.linalg.norm(step[:3]) < epsilon and np.linalg.norm(step[3:]) < epsilon:
            break
    return T
