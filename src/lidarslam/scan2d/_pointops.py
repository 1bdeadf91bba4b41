"""Small vectorised helpers shared by the point-level baselines (ICP, PL-ICP, CSM).

Private to :mod:`lidarslam.scan2d`: input checks, local line normals and the
point-to-line information matrix used for the degeneracy test.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from lidarslam.errors import ConfigError, MatchError


def check_points(points: ArrayLike, what: str, minimum: int) -> NDArray[np.float64]:
    """``points`` as a finite (N, 2) float64 array with N >= ``minimum``, else :class:`MatchError`."""
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise MatchError(f"{what}: cannot be read as an (N, 2) float array") from err
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise MatchError(f"{what}: expected an (N, 2) array of points, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        bad = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        raise MatchError(f"{what}: point {bad} is NaN or inf")
    if pts.shape[0] < minimum:
        raise MatchError(f"{what}: {pts.shape[0]} points, at least {minimum} needed")
    return np.ascontiguousarray(pts)


def rotate(points: NDArray[np.float64], theta: float) -> NDArray[np.float64]:
    """(N, 2) points rotated by ``theta`` radians about the origin."""
    c, s = np.cos(theta), np.sin(theta)
    out = np.empty_like(points)
    out[:, 0] = c * points[:, 0] - s * points[:, 1]
    out[:, 1] = s * points[:, 0] + c * points[:, 1]
    return out


def pca_normals(points: NDArray[np.float64], tree: cKDTree, k: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Unit normals of the local line through each point's ``k`` nearest neighbours.

    Returns (normals (N, 2), planarity (N,)): planarity = 1 - λmin/λmax of the neighbourhood
    scatter, near 1 on a wall and near 0 on a blob. Closed-form 2x2 eigenvectors, no loop.
    """
    k = int(min(k, points.shape[0]))
    _, idx = tree.query(points, k=k, workers=1)
    nb = points[idx.reshape(points.shape[0], k)]
    centred = nb - nb.mean(axis=1, keepdims=True)
    sxx = np.einsum("nk,nk->n", centred[:, :, 0], centred[:, :, 0])
    syy = np.einsum("nk,nk->n", centred[:, :, 1], centred[:, :, 1])
    sxy = np.einsum("nk,nk->n", centred[:, :, 0], centred[:, :, 1])
    # the line direction is the major axis: angle phi with tan(2 phi) = 2 sxy / (sxx - syy)
    phi = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    normals = np.column_stack((-np.sin(phi), np.cos(phi)))
    half_trace = 0.5 * (sxx + syy)
    root = np.sqrt(np.maximum(0.25 * (sxx - syy) ** 2 + sxy**2, 0.0))
    lam_max, lam_min = half_trace + root, half_trace - root
    planarity = np.where(lam_max > 0.0, 1.0 - lam_min / np.maximum(lam_max, 1e-300), 0.0)
    return normals, planarity


def line_jacobian(normals: NDArray[np.float64], rotated_cur: NDArray[np.float64]) -> NDArray[np.float64]:
    """(K, 3) Jacobian of the point-to-line residual ``n · (R p + t - q)`` w.r.t. (x, y, theta).

    rotated_cur: ``R p`` for each matched current point (before the translation is added).
    """
    d_theta = normals[:, 0] * -rotated_cur[:, 1] + normals[:, 1] * rotated_cur[:, 0]
    return np.column_stack((normals[:, 0], normals[:, 1], d_theta))


def is_degenerate(
    jacobian: NDArray[np.float64], length_m: float, *, min_fraction: float, min_angle_rad: float = math.radians(20.0)
) -> tuple[bool, float, float, NDArray[np.float64]]:
    """Whether point-to-line residuals leave a direction of (x, y, theta) unconstrained.

    jacobian: (K, 3) rows of :func:`line_jacobian`. The rotation is scaled by a characteristic
    length (metres) so that the three axes are comparable. The weakest direction ``v`` of
    ``J^T J`` is constrained only by rows that are not nearly orthogonal to it: the match is
    degenerate when fewer than ``min_fraction`` of the rows make an angle of more than
    ``min_angle_rad`` with the plane orthogonal to ``v``. Counting rows rather than summing
    them keeps the noise in the normals (a corridor's walls are never exactly parallel in a
    noisy scan) from passing for information. The normals should come from a line fit over
    about ten neighbours: two-point normals are too noisy for this test.
    Returns (degenerate, λmin/λmax, fraction, the weakest direction as a unit (3,) vector in
    (x, y, theta) units).
    """
    unit_x = np.array([1.0, 0.0, 0.0])
    if jacobian.shape[0] < 3:
        return True, 0.0, 0.0, unit_x
    scaled = jacobian * np.array([1.0, 1.0, 1.0 / max(length_m, 1e-6)])
    w, v = np.linalg.eigh(scaled.T @ scaled)
    if not np.isfinite(w).all() or w[-1] <= 0.0:
        return True, 0.0, 0.0, unit_x
    ratio = float(max(w[0], 0.0) / w[-1])
    norms = np.linalg.norm(scaled, axis=1)
    along = np.abs(scaled @ v[:, 0]) / np.maximum(norms, 1e-300)
    fraction = float(np.mean(along > math.sin(min_angle_rad)))
    direction = v[:, 0] * np.array([1.0, 1.0, 1.0 / max(length_m, 1e-6)])
    return fraction < min_fraction, ratio, fraction, direction / np.linalg.norm(direction)


def inflate_along(
    covariance: NDArray[np.float64], direction: NDArray[np.float64], variance: float
) -> NDArray[np.float64]:
    """``covariance + variance * d d^T``: an unconstrained direction ``d`` (unit (3,)) made honest."""
    d = direction.reshape(3, 1)
    return np.asarray(covariance + variance * (d @ d.T), dtype=np.float64)


def covariance_from_information(hessian: NDArray[np.float64], sigma2: float) -> NDArray[np.float64]:
    """``sigma2 * H^-1``, symmetrised; a pseudo-inverse with a huge variance where H is singular."""
    try:
        inv = np.linalg.inv(hessian)
        if not np.isfinite(inv).all():
            raise np.linalg.LinAlgError("non-finite inverse")
    except np.linalg.LinAlgError:
        w, v = np.linalg.eigh(0.5 * (hessian + hessian.T))
        w = np.where(w > 1e-12 * max(float(w[-1]), 1e-300), 1.0 / np.maximum(w, 1e-300), 1e12)
        inv = (v * w) @ v.T
    cov = sigma2 * inv
    return np.asarray(0.5 * (cov + cov.T), dtype=np.float64)


def check_iterative_config(config: Any) -> None:
    """The checks every ICP-style config shares (iterations, correspondence gates, trimming, matches)."""
    name = type(config).__name__
    if config.max_iterations < 1:
        raise ConfigError(f"{name}.max_iterations must be >= 1, got {config.max_iterations}")
    if not 0.0 < config.min_correspondence_m <= config.max_correspondence_m:
        raise ConfigError(
            f"{name} needs 0 < min_correspondence_m <= max_correspondence_m, got "
            f"{config.min_correspondence_m} and {config.max_correspondence_m}"
        )
    if not 0.0 < config.gate_decay <= 1.0:
        raise ConfigError(f"{name}.gate_decay must be in (0, 1], got {config.gate_decay}")
    if not 0.0 < config.trim_fraction <= 1.0:
        raise ConfigError(f"{name}.trim_fraction must be in (0, 1], got {config.trim_fraction}")
    if config.min_matches < 3:
        raise ConfigError(f"{name}.min_matches must be >= 3, got {config.min_matches}")
