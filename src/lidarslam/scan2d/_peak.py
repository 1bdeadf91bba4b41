"""The shape of a correlative score peak: sub-cell vertex, Olson's covariance, principal axes.

Private helpers of :mod:`lidarslam.scan2d.correlative`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def parabola_peak(left: float, centre: float, right: float) -> float:
    """Offset in (-0.5, 0.5) steps of the vertex of the parabola through three equally spaced values."""
    curvature = left - 2.0 * centre + right
    if not (np.isfinite(curvature) and curvature < 0.0):
        return 0.0
    return float(np.clip(0.5 * (left - right) / curvature, -0.5, 0.5))


def peak_axes(local: NDArray[np.float64], res: float, dtheta: float, reach: float) -> NDArray[np.float64]:
    """Principal axes (3, 3), columns unit in (x, y, theta), of the score's curvature at its peak.

    local: (5, 5, 5) scores over (theta, x, y) steps centred on the peak. A quadratic is
    fitted by least squares; the rotation is scaled by ``reach`` (metres) to compare it with
    the translations. Falls back to the coordinate axes when the fit is impossible.
    """
    u, v, w = np.meshgrid(*(np.arange(-2.0, 3.0),) * 3, indexing="ij")
    u, v, w = u.ravel(), v.ravel(), w.ravel()
    design = np.column_stack((np.ones_like(u), u, v, w, u * u, v * v, w * w, u * v, u * w, v * w))
    values = local.ravel()
    finite = np.isfinite(values)
    if finite.sum() < design.shape[1]:
        return np.eye(3)
    coef, *_ = np.linalg.lstsq(design[finite], values[finite], rcond=None)
    H = -np.array(
        [
            [2.0 * coef[4], coef[7], coef[8]],
            [coef[7], 2.0 * coef[5], coef[9]],
            [coef[8], coef[9], 2.0 * coef[6]],
        ]
    )
    scale = 1.0 / np.array([dtheta * reach, res, res])  # steps -> metres (rotation as arc at reach)
    _, vec = np.linalg.eigh(H * scale[:, None] * scale[None, :])
    # (theta * reach, x, y) metres -> (x, y, theta) with the rotation as an arc at ``reach``
    axes = np.vstack((vec[1], vec[2], vec[0] / max(reach, 1e-6)))
    return np.asarray(axes / np.linalg.norm(axes, axis=0), dtype=np.float64)


def weighted_covariance(poses: NDArray[np.float64], log_weights: NDArray[np.float64]) -> NDArray[np.float64]:
    """Covariance (3, 3) of ``poses`` (K, 3) under weights ``exp(log_weights)`` (Olson's estimate)."""
    finite = np.isfinite(log_weights)
    if not finite.any():
        return np.zeros((3, 3))
    w = np.exp(np.where(finite, log_weights - np.max(log_weights[finite]), -np.inf))
    w /= w.sum()
    mean = w @ poses
    centred = poses - mean
    return np.asarray((centred * w[:, None]).T @ centred, dtype=np.float64)
