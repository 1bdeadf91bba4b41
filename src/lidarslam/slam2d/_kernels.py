"""Compiled inner loops of slam2d (numba), cached on disk after the first run: the point-to-line registration,
its bucket grid, the occupancy grid's rays, the keyframes' normals and voxels (branch and bound's scores are in
:mod:`lidarslam.slam2d._search_kernels`).

One Gauss-Newton iteration of :func:`lidarslam.slam2d.localmap.register_points` needs about thirty numpy
calls on arrays of a few hundred points, and numpy pays microseconds per call whatever the size; this
kernel does the per-point work (rotate, residual, Cauchy weight, Jacobian, normal equations) in one loop.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from lidarslam.scan2d._match_kernels import add_weighted_row
from lidarslam.slam2d._search_kernels import node_scores

FloatArray = NDArray[np.float64]


@numba.njit(cache=True, fastmath=False, nogil=True)
def point_to_line_step(  # pragma: no cover - compiled
    px: FloatArray,
    py: FloatArray,
    nx: FloatArray,
    ny: FloatArray,
    nq: FloatArray,
    x: float,
    y: float,
    theta: float,
    scale: float,
    H: FloatArray,
    g: FloatArray,
    r: FloatArray,
    w: FloatArray,
) -> None:
    """Normal equations of the point-to-line residuals at pose (x, y, theta).

    px, py: matched current points (K,) in their own frame; nx, ny, nq: the matched map lines' unit
    normals and offsets (K,). Fills H (3, 3) = Σ w JᵀJ, g (3,) = Σ w Jᵀ r, and the residuals r (K,)
    and Cauchy weights w (K,) with the given scale (metres).
    """
    c = math.cos(theta)
    s = math.sin(theta)
    for a in range(3):
        g[a] = 0.0
        for b in range(3):
            H[a, b] = 0.0
    inv_scale = 1.0 / scale
    for k in range(px.shape[0]):
        rx = c * px[k] - s * py[k]
        ry = s * px[k] + c * py[k]
        res = nx[k] * (rx + x) + ny[k] * (ry + y) - nq[k]
        u = res * inv_scale
        wk = 1.0 / (1.0 + u * u)
        j0 = nx[k]
        j1 = ny[k]
        j2 = ny[k] * rx - nx[k] * ry
        r[k] = res
        w[k] = wk
        add_weighted_row(H, g, wk, j0, j1, j2, res)
    H[1, 0] = H[0, 1]
    H[2, 0] = H[0, 2]
    H[2, 1] = H[1, 2]


@numba.njit(cache=True, fastmath=False, nogil=True)
def grid_build(  # pragma: no cover - compiled
    points: FloatArray, origin_x: float, origin_y: float, inv_cell: float, n_x: int, n_y: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Bucket (N, 2) points into a dense n_x x n_y grid: (order, starts), CSR style.

    The points of cell ``c = ix * n_y + iy`` are ``order[starts[c]:starts[c + 1]]``, in input order.
    """
    n = points.shape[0]
    keys = np.empty(n, dtype=np.int64)
    starts = np.zeros(n_x * n_y + 1, dtype=np.int64)
    for i in range(n):
        ix = int((points[i, 0] - origin_x) * inv_cell)
        iy = int((points[i, 1] - origin_y) * inv_cell)
        keys[i] = ix * n_y + iy
        starts[keys[i] + 1] += 1
    for c in range(n_x * n_y):
        starts[c + 1] += starts[c]
    fill = starts[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    for i in range(n):
        order[fill[keys[i]]] = i
        fill[keys[i]] += 1
    return order, starts


@numba.njit(cache=True, fastmath=False, nogil=True)
def grid_nearest(  # pragma: no cover - compiled
    points: FloatArray,
    order: NDArray[np.int64],
    starts: NDArray[np.int64],
    origin_x: float,
    origin_y: float,
    inv_cell: float,
    n_x: int,
    n_y: int,
    query: FloatArray,
    max_distance: float,
    out_index: NDArray[np.int64],
) -> None:
    """Exact nearest grid point of each query point within ``max_distance`` (<= one cell), else -1.

    Ties go to the lowest point index (deterministic).
    """
    limit = max_distance * max_distance
    for m in range(query.shape[0]):
        qx = query[m, 0]
        qy = query[m, 1]
        fx = (qx - origin_x) * inv_cell
        fy = (qy - origin_y) * inv_cell
        best = limit
        best_i = -1
        if fx > -1.0 and fy > -1.0 and fx < n_x + 1.0 and fy < n_y + 1.0:
            cx = math.floor(fx)
            cy = math.floor(fy)
            cell = 1.0 / inv_cell
            # The query's own cell first, then the 8 around it, each skipped when even its nearest edge
            # is farther than the best point found so far.
            for step in range(9):
                ix = cx + (0, -1, 1, 0, 0, -1, -1, 1, 1)[step]
                iy = cy + (0, 0, 0, -1, 1, -1, 1, -1, 1)[step]
                if ix < 0 or iy < 0 or ix >= n_x or iy >= n_y:
                    continue
                gx = max(origin_x + ix * cell - qx, 0.0, qx - (origin_x + (ix + 1) * cell))
                gy = max(origin_y + iy * cell - qy, 0.0, qy - (origin_y + (iy + 1) * cell))
                if gx * gx + gy * gy >= best:
                    continue
                c = ix * n_y + iy
                for j in range(starts[c], starts[c + 1]):
                    p = order[j]
                    dx = points[p, 0] - qx
                    dy = points[p, 1] - qy
                    d2 = dx * dx + dy * dy
                    if d2 < best or (d2 == best and best_i >= 0 and p < best_i):
                        best = d2
                        best_i = p
        out_index[m] = best_i


@numba.njit(cache=True, fastmath=False, nogil=True)
def cast_rays(  # pragma: no cover - compiled
    log_odds: NDArray[np.float32],
    origins: FloatArray,
    ends: FloatArray,
    offsets: NDArray[np.int64],
    lo_x: float,
    lo_y: float,
    res: float,
    width: int,
    miss: float,
    hit: float,
    lo_clip: float,
    hi_clip: float,
) -> None:
    """Add every scan to the flat (H * W) float32 ``log_odds``, in order, the way the numpy rendering did.

    Scan k: sensor at ``origins[k]``, beam ends ``ends[offsets[k]:offsets[k + 1]]`` (world metres). A beam is
    sampled at ``steps = max(ceil(length / (0.7 res)), 1)`` points ``origin + vec · i / steps``, i < steps;
    per scan each crossed cell that no beam ends in gains ``miss`` once, each end cell ``hit`` once, each
    touched cell then clipped to [lo_clip, hi_clip].
    """
    n_cells = log_odds.size
    seen = np.zeros(n_cells, dtype=np.int64)  # the last scan (k + 1) that touched the cell
    ended = np.zeros(n_cells, dtype=np.int64)  # the last scan (k + 1) a beam ended in the cell
    m = np.float32(miss)
    h = np.float32(hit)
    cmin = np.float32(lo_clip)
    cmax = np.float32(hi_clip)
    for k in range(origins.shape[0]):
        tag = k + 1
        ox, oy = origins[k, 0], origins[k, 1]
        for j in range(offsets[k], offsets[k + 1]):
            c = math.floor((ends[j, 1] - lo_y) / res) * width + math.floor((ends[j, 0] - lo_x) / res)
            ended[c] = tag
        for j in range(offsets[k], offsets[k + 1]):
            vx, vy = ends[j, 0] - ox, ends[j, 1] - oy
            steps = max(math.ceil(math.hypot(vx, vy) / (0.7 * res)), 1)
            for i in range(steps):
                t = i / steps
                c = math.floor((oy + vy * t - lo_y) / res) * width + math.floor((ox + vx * t - lo_x) / res)
                if seen[c] != tag and ended[c] != tag:
                    seen[c] = tag
                    v = log_odds[c] + m
                    log_odds[c] = min(max(v, cmin), cmax)
        for j in range(offsets[k], offsets[k + 1]):
            c = math.floor((ends[j, 1] - lo_y) / res) * width + math.floor((ends[j, 0] - lo_x) / res)
            if seen[c] != tag:
                seen[c] = tag
                v = log_odds[c] + h
                log_odds[c] = min(max(v, cmin), cmax)


@numba.njit(cache=True, fastmath=False, nogil=True)
def matched_lines(  # pragma: no cover - compiled
    points: FloatArray,
    c: float,
    s: float,
    x: float,
    y: float,
    map_points: FloatArray,
    order: NDArray[np.int64],
    starts: NDArray[np.int64],
    origin_x: float,
    origin_y: float,
    inv_cell: float,
    n_x: int,
    n_y: int,
    max_distance: float,
    map_nx: FloatArray,
    map_ny: FloatArray,
    map_nq: FloatArray,
    out: FloatArray,
) -> int:
    """The (N, 2) ``points`` moved by (x, y; cos c, sin s), each matched to its nearest map point within
    ``max_distance`` (:func:`grid_nearest`'s rule); the K matched rows of ``out`` (5, N) are the points'
    own coordinates and their map point's line (px, py, nx, ny, nq), in input order. Returns K."""
    n = points.shape[0]
    query = np.empty((n, 2))
    for m in range(n):
        query[m, 0] = c * points[m, 0] - s * points[m, 1] + x
        query[m, 1] = s * points[m, 0] + c * points[m, 1] + y
    index = np.empty(n, dtype=np.int64)
    grid_nearest(map_points, order, starts, origin_x, origin_y, inv_cell, n_x, n_y, query, max_distance, index)
    k = 0
    for m in range(n):
        i = index[m]
        if i >= 0:
            out[0, k] = points[m, 0]
            out[1, k] = points[m, 1]
            out[2, k] = map_nx[i]
            out[3, k] = map_ny[i]
            out[4, k] = map_nq[i]
            k += 1
    return k


@numba.njit(cache=True, fastmath=False, nogil=True)
def line_moments(  # pragma: no cover - compiled
    points: FloatArray, window: int, terms: FloatArray, ok: NDArray[np.bool_]
) -> None:
    """The PCA of each of the (M, 2) beam-ordered ``points``' ±``window`` neighbours (indices clipped at the ends):
    ``terms[i]`` = (2 c_xy, c_xx - c_yy) of its covariance, whose half arctan2 is the line's direction, and
    ``ok[i]`` whether it is a line (every neighbour within 0.1 m + 5 % of the range per beam apart, a clear
    dominant direction, not within ``window`` of an end). M >= 2 window + 1. The sums run in the order of
    numpy's per-offset accumulation, so every value equals :func:`lidarslam.slam2d.localmap.estimate_normals`'s."""
    m = points.shape[0]
    count = float(2 * window + 1)
    for i in range(m):
        max_gap = 0.1 + 0.05 * np.hypot(points[i, 0], points[i, 1])
        sx = sy = sxx = syy = sxy = 0.0
        good = window <= i < m - window
        for off in range(-window, window + 1):
            j = min(max(i + off, 0), m - 1)
            qx = points[j, 0] - points[i, 0]
            qy = points[j, 1] - points[i, 1]
            if np.hypot(qx, qy) > max_gap * max(1, abs(off)):
                good = False
            sx += qx
            sy += qy
            sxx += qx * qx
            syy += qy * qy
            sxy += qx * qy
        mx = sx / count
        my = sy / count
        cxx = sxx / count - mx * mx
        cyy = syy / count - my * my
        cxy = sxy / count - mx * my
        tr = cxx + cyy
        disc = math.sqrt(max(tr * tr / 4.0 - (cxx * cyy - cxy * cxy), 0.0))
        lam_small = tr / 2.0 - disc
        lam_big = tr / 2.0 + disc
        terms[i, 0] = 2.0 * cxy
        terms[i, 1] = cxx - cyy
        ok[i] = good and lam_big > 1e-8 and lam_small < 0.1 * lam_big


@numba.njit(cache=True, fastmath=False, nogil=True)
def first_of_each_key(keys: NDArray[np.int64], n_keys: int) -> NDArray[np.int64]:  # pragma: no cover - compiled
    """Indices of the first occurrence of each key in ``keys`` (each in [0, n_keys)), in input order."""
    seen = np.zeros(n_keys, dtype=np.bool_)
    out = np.empty(keys.shape[0], dtype=np.int64)
    n = 0
    for i in range(keys.shape[0]):
        k = keys[i]
        if not seen[k]:
            seen[k] = True
            out[n] = i
            n += 1
    return out[:n]


def warm_up() -> None:
    """Compile (or load from numba's disk cache) every kernel on a tiny problem, outside any timing."""
    z = np.zeros(2)
    point_to_line_step(z, z, z + 1.0, z, z, 0.0, 0.0, 0.0, 0.1, np.zeros((3, 3)), np.zeros(3), np.zeros(2), np.zeros(2))
    pts = np.array([[0.0, 0.0], [0.3, 0.1]])
    order, starts = grid_build(pts, 0.0, 0.0, 2.0, 2, 2)
    grid_nearest(pts, order, starts, 0.0, 0.0, 2.0, 2, 2, pts, 0.5, np.empty(2, dtype=np.int64))
    matched_lines(pts, 1.0, 0.0, 0.0, 0.0, pts, order, starts, 0.0, 0.0, 2.0, 2, 2, 0.5, z, z, z, np.empty((5, 2)))
    cast_rays(np.zeros(4, dtype=np.float32), pts[:1], pts[1:], np.array([0, 1]), 0.0, 0.0, 1.0, 2, -0.4, 0.9, -2.0, 3.5)
    node_scores(np.zeros((2, 2), dtype=np.float32), np.zeros((1, 1, 2), dtype=np.int32), np.zeros(1, dtype=np.int64),
                np.zeros((1, 2), dtype=np.int64), np.empty(1))
    line_moments(np.zeros((3, 2)), 1, np.empty((3, 2)), np.empty(3, dtype=np.bool_))
    first_of_each_key(np.zeros(2, dtype=np.int64), 1)

