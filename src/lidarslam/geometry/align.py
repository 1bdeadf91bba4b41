"""Least-squares alignment of corresponding point sets.

Umeyama, "Least-squares estimation of transformation parameters between two
point patterns", IEEE PAMI 1991.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lidarslam.errors import GeometryError


def umeyama(
    source: ArrayLike, target: ArrayLike, *, with_scale: bool = False
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Rotation R, translation t and scale s minimising ``|target - (s R source + t)|²``.

    source, target: (N, D) corresponding points, D = 2 or 3.
    """
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2:
        raise GeometryError(f"umeyama needs two (N, D) arrays of one shape, got {src.shape} and {dst.shape}")
    n, dim = src.shape
    if n < dim:
        raise GeometryError(f"umeyama needs at least {dim} point pairs, got {n}")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    src_c, dst_c = src - mu_src, dst - mu_dst
    cov = dst_c.T @ src_c / n
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(dim)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[-1, -1] = -1.0
    R = U @ S @ Vt
    var_src = float((src_c**2).sum() / n)
    scale = float(np.trace(np.diag(d) @ S) / var_src) if with_scale and var_src > 0 else 1.0
    t = mu_dst - scale * R @ mu_src
    return R, t, scale
