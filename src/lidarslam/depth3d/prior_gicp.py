"""GICP with the motion prior inside the Gauss-Newton loop (a few iterations after small_gicp's answer).

:func:`lidarslam.depth3d.motion.fuse_with_prior` weighs a registration against the prediction with the
registration's Hessian at its own optimum, i.e. with the correspondences of that optimum. Where the scene
constrains the pose weakly (a fast turn, one wall), GICP's optimum can sit centimetres from the truth with
the rotation a degree or two off (the camera centre then moves with the lever arm), and those correspondences
no longer hold at the fused pose. Here the correspondences are searched again at the current estimate and
each step minimises the GICP cost plus the prior's::

    sum_i e_i^T (2 C_t,i)^-1 e_i  +  (d - d_p)^T P (d - d_p),   e_i = t_i - T s_i

in small_gicp's right perturbation ``T @ exp(d)`` (rotation, translation) and with its plane-regularised
covariances, so ``P`` (:func:`lidarslam.depth3d.motion.prior_information`) has the meaning it has in the
fusion. GICP's ``C_t + R C_s R^T`` is taken as ``2 R C_s R^T`` (the target's surface is the source's once
aligned): the source is the small cloud (hundreds to a few thousand points, against a local map of tens of
thousands), its information is computed once per frame, and in the source's frame ``R^T J = [[s]x, -I]``
does not depend on the pose. (The target's covariances instead cost 20 ms to copy out of small_gicp at
every local map; the full ``C_t + R C_s R^T`` needs both and a 3x3 inverse per point and step.) Numpy and
small_gicp's KD-tree only; deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d.motion import se3_exp, se3_log


@dataclass(frozen=True, eq=False)
class GaussianSource:
    """A source's points (M, 3) metres and the information of each point (M, 3, 3) 1/m², ``(2 C)^-1`` of its
    covariance ``C``, both in the source's frame."""

    points: NDArray[np.float64]
    infos: NDArray[np.float64]


def gaussian_source(native_cloud: Any) -> GaussianSource:
    """Points and per-point information of a small_gicp PointCloud with covariances."""
    pts = np.ascontiguousarray(np.asarray(native_cloud.points())[:, :3], dtype=np.float64)
    covs = np.asarray(native_cloud.covs(), dtype=np.float64)[:, :3, :3]
    return GaussianSource(pts, np.asarray(np.linalg.inv(2.0 * covs), dtype=np.float64))


def target_points(native_cloud: Any) -> NDArray[np.float64]:
    """(N, 3) points of a small_gicp PointCloud (a target serves many frames: copy once)."""
    return np.ascontiguousarray(np.asarray(native_cloud.points())[:, :3], dtype=np.float64)


def _skew(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    out = np.zeros((*v.shape, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


def refine_with_prior(target: NDArray[np.float64], tree: Any, source: GaussianSource, T_init: NDArray[np.float64],
                      T_prior: NDArray[np.float64], P: NDArray[np.float64], *, max_correspondence_m: float,
                      iterations: int, epsilon: float = 1e-4) -> NDArray[np.float64]:
    """T_target_source (4, 4) after at most ``iterations`` Gauss-Newton steps of the GICP cost of the source
    against the target points (N, 3) (``tree``: small_gicp's KD-tree of them) plus the prior
    ``N(T_prior, P^-1)`` (P (6, 6), rotation then translation), from ``T_init``; stops once a step is below
    ``epsilon`` (rad and m). Fewer than 6 correspondences leave the pose as it is."""
    T = np.array(T_init, dtype=np.float64)
    for _ in range(iterations):
        R, t = T[:3, :3], T[:3, 3]
        moved = source.points @ R.T + t
        idx, d2 = tree.batch_nearest_neighbor_search(moved)
        idx, d2 = np.asarray(idx), np.asarray(d2)
        ok = (idx >= 0) & (d2 < max_correspondence_m**2)
        if int(ok.sum()) < 6:
            break
        e = (target[idx[ok]] - moved[ok]) @ R  # residuals in the source's frame, R^T e
        Js = np.zeros((int(ok.sum()), 3, 6))  # R^T J = [[s]x, -I]
        Js[:, :, :3] = _skew(source.points[ok])
        Js[:, 0, 3] = Js[:, 1, 4] = Js[:, 2, 5] = -1.0
        JtM = np.matmul(Js.transpose(0, 2, 1), source.infos[ok])  # (n, 6, 3)
        H = np.tensordot(JtM, Js, axes=([0, 2], [0, 1]))
        b = np.matmul(JtM, e[:, :, None]).sum(axis=0)[:, 0]
        d_p = se3_log(np.linalg.inv(T) @ T_prior)
        step = np.linalg.solve(H + P, P @ d_p - b)
        if not np.all(np.isfinite(step)):
            break
        T = T @ se3_exp(step)
        if np.linalg.norm(step[:3]) < epsilon and np.linalg.norm(step[3:]) < epsilon:
            break
    return T


def inlier_fraction(tree: Any, source: GaussianSource, T: NDArray[np.float64], *,
                    max_correspondence_m: float) -> float:
    """The fraction in [0, 1] of the source's points that have a target point (``tree``: small_gicp's KD-tree)
    within ``max_correspondence_m`` at ``T`` (4, 4): small_gicp's fitness, for a pose it did not compute."""
    if len(source.points) == 0:
        return 0.0
    moved = source.points @ T[:3, :3].T + T[:3, 3]
    idx, d2 = tree.batch_nearest_neighbor_search(moved)
    ok = (np.asarray(idx) >= 0) & (np.asarray(d2) < max_correspondence_m**2)
    return float(ok.sum()) / len(source.points)
