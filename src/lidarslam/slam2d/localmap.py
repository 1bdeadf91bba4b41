"""The local map of the front end: keyframe points with normals, and point-to-line registration against it.

Each keyframe keeps its points in its own frame with a normal per point (PCA over neighbouring beams).
The local map gathers the last keyframes' points in the world frame into one k-d tree, so a scan is
registered against many scans at once (KISS-ICP's idea, here with point-to-line residuals as in
Censi's PL-ICP, 2008). Gauss-Newton with Cauchy weights and an optional pose prior (the odometry).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from lidarslam.geometry import SE2
from lidarslam.scan2d import MatchResult
from lidarslam.slam2d._kernels import (
    first_of_each_key,
    grid_build,
    grid_nearest,
    line_moments,
    matched_lines,
    point_to_line_step,
)
from lidarslam.types import LaserScan

FloatArray = NDArray[np.float64]


def scan_points(scan: LaserScan, min_range_m: float, max_range_m: float) -> FloatArray:
    """Valid returns within [min_range_m, max_range_m] as (M, 2) points in the robot base frame, beam order."""
    ok = scan.valid_mask() & (scan.ranges >= min_range_m) & (scan.ranges <= max_range_m)
    r, a = scan.ranges[ok], scan.angles[ok]
    pts = np.column_stack((r * np.cos(a), r * np.sin(a)))
    return scan.T_base_laser.apply(pts)


def voxel_downsample(points: FloatArray, voxel_m: float) -> NDArray[np.intp]:
    """Indices of the first point in every occupied voxel (deterministic, in input order)."""
    if points.shape[0] == 0 or voxel_m <= 0.0:
        return np.arange(points.shape[0])
    cells = np.floor(points / voxel_m).astype(np.int64)
    # One int64 key per voxel (row-wise np.unique is an order of magnitude slower).
    cells -= cells.min(axis=0)
    width = int(cells[:, 1].max()) + 1
    keys = cells[:, 0] * width + cells[:, 1]
    n_keys = (int(cells[:, 0].max()) + 1) * width
    if n_keys <= 512 * points.shape[0] + 65536:  # a table of every voxel is cheap: one pass over the points
        return first_of_each_key(keys, n_keys)
    _, first = np.unique(keys, return_index=True)
    return np.sort(first)


def estimate_normals(points: FloatArray, window: int) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Unit normals of (M, 2) points in beam order from the PCA of ±window neighbours.

    Returns normals (M, 2) and a mask of points whose neighbourhood is a line (close neighbours,
    a clear dominant direction). Corners and isolated returns are masked out.
    """
    m = points.shape[0]
    normals = np.zeros((m, 2))
    ok = np.zeros(m, dtype=bool)
    if m < 2 * window + 1:
        return normals, ok
    terms = np.empty((m, 2))
    line_moments(np.ascontiguousarray(points, dtype=np.float64), window, terms, ok)
    # The trigonometry stays in numpy: its vectorised sin, cos and arctan2 differ from libm's in the last bit.
    angle = 0.5 * np.arctan2(terms[:, 0], terms[:, 1])  # direction of the line
    normals[:, 0] = -np.sin(angle)
    normals[:, 1] = np.cos(angle)
    return normals, ok


@dataclass
class PointMap:
    """Points (N, 2) and unit normals (N, 2) in one frame, with a lazily built k-d tree."""

    points: FloatArray
    normals: FloatArray
    _tree: cKDTree | None = field(default=None, repr=False, compare=False)
    _grid: _CellGrid | None = field(default=None, repr=False, compare=False)
    _columns: tuple[FloatArray, FloatArray, FloatArray] | None = field(default=None, repr=False, compare=False)

    def normal_columns(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Normal x, normal y and normal·point of every map point (the line offsets), cached."""
        if self._columns is None:
            nx = np.ascontiguousarray(self.normals[:, 0])
            ny = np.ascontiguousarray(self.normals[:, 1])
            self._columns = (nx, ny, nx * self.points[:, 0] + ny * self.points[:, 1])
        return self._columns

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.points, balanced_tree=False, compact_nodes=False)
        return self._tree

    def nearest(self, query: FloatArray, max_distance_m: float, cell_m: float) -> NDArray[np.int64]:
        """Index of the exact nearest map point of each (M, 2) query point within ``max_distance_m``, else -1.

        A bucket grid of ``cell_m`` cells (``max_distance_m`` <= ``cell_m``) is built on first use; a map
        too wide for a dense grid of that cell falls back on the k-d tree.
        """
        grid = self.cell_grid(cell_m)
        if grid.order.size == 0 and self.points.shape[0] > 0:
            dist, idx = self.tree.query(query, distance_upper_bound=max_distance_m)
            return np.where(dist <= max_distance_m, idx, -1).astype(np.int64)
        out = np.empty(query.shape[0], dtype=np.int64)
        grid_nearest(self.points, *grid.kernel_args(), np.ascontiguousarray(query), min(max_distance_m, grid.cell), out)
        return out

    def cell_grid(self, cell_m: float) -> _CellGrid:
        """The points bucketed in cells of ``cell_m`` (built on first use; empty order: too wide a map)."""
        grid = self._grid
        if grid is None or grid.cell != cell_m:
            grid = self._grid = _CellGrid.build(self.points, cell_m)
        return grid

    @property
    def size(self) -> int:
        return int(self.points.shape[0])

    def __getstate__(self) -> dict[str, object]:
        return {"points": self.points, "normals": self.normals}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.points = state["points"]  # type: ignore[assignment]
        self.normals = state["normals"]  # type: ignore[assignment]
        self._tree = None
        self._grid = None
        self._columns = None

    @staticmethod
    def merge(parts: list[tuple[SE2, FloatArray, FloatArray]], voxel_m: float) -> PointMap:
        """Points and normals of several frames moved by their poses into one frame, voxel-thinned."""
        if not parts:
            return PointMap(np.zeros((0, 2)), np.zeros((0, 2)))
        pts = np.vstack([T.apply(p) for T, p, _ in parts])
        nrm = np.vstack([n @ T.rotation.T for T, _, n in parts])
        keep = voxel_downsample(pts, voxel_m)
        return PointMap(pts[keep], nrm[keep])


@dataclass(frozen=True)
class _CellGrid:
    """Points bucketed in a dense grid (CSR: ``order[starts[c]:starts[c+1]]``); empty order: too wide."""

    cell: float
    origin: tuple[float, float]
    n_x: int
    n_y: int
    order: NDArray[np.int64]
    starts: NDArray[np.int64]

    MAX_CELLS = 4_000_000

    def kernel_args(self) -> tuple[NDArray[np.int64], NDArray[np.int64], float, float, float, int, int]:
        """(order, starts, origin x, origin y, 1 / cell, n_x, n_y): the grid as the compiled search takes it."""
        return self.order, self.starts, self.origin[0], self.origin[1], 1.0 / self.cell, self.n_x, self.n_y

    @staticmethod
    def build(points: FloatArray, cell_m: float) -> _CellGrid:
        empty = np.zeros(0, dtype=np.int64)
        if points.shape[0] == 0:
            return _CellGrid(cell_m, (0.0, 0.0), 1, 1, empty, np.zeros(2, dtype=np.int64))
        lo = points.min(axis=0)
        n_x, n_y = (np.floor((points.max(axis=0) - lo) / cell_m).astype(np.int64) + 1).tolist()
        if n_x * n_y > _CellGrid.MAX_CELLS:
            return _CellGrid(cell_m, (float(lo[0]), float(lo[1])), 1, 1, empty, empty)
        pts = np.ascontiguousarray(points, dtype=np.float64)
        order, starts = grid_build(pts, float(lo[0]), float(lo[1]), 1.0 / cell_m, int(n_x), int(n_y))
        return _CellGrid(cell_m, (float(lo[0]), float(lo[1])), int(n_x), int(n_y), order, starts)


@dataclass(frozen=True)
class PosePrior:
    """A Gaussian prior on the world pose: mean and (3, 3) information of (x, y, theta) in the world frame."""

    mean: SE2
    information: FloatArray


def prior_information(mean: SE2, sigma_xy_m: float, sigma_theta_rad: float) -> FloatArray:
    """Information of an isotropic (robot-frame) prior rotated into the world frame (it stays isotropic)."""
    del mean
    return np.diag([1.0 / sigma_xy_m**2, 1.0 / sigma_xy_m**2, 1.0 / sigma_theta_rad**2])


def register_points(
    local_map: PointMap,
    points: FloatArray,
    initial: SE2,
    *,
    prior: PosePrior | None = None,
    max_correspondence_m: float = 0.5,
    min_correspondence_m: float = 0.1,
    iterations: int = 30,
    tolerance: float = 1e-4,
    point_sigma_m: float = 0.03,
    requery_m: float = 0.0,
    requery_rad: float = 0.0,
    prior_huber_k: float = 0.0,
) -> MatchResult:
    """Align ``points`` (N, 2, current frame) to ``local_map`` (reference frame) by point-to-line Gauss-Newton.

    Returns a MatchResult whose ``T_ref_cur`` is the pose of the current frame in the map frame,
    ``covariance`` (3, 3) from the inverse Hessian scaled by the residual variance, ``score`` the
    fraction of points within ``min_correspondence_m`` of a map line, ``degenerate`` when one direction
    is barely constrained. ``details`` holds ``min_eigen`` (normalised translational constraint).
    Each point-to-line residual counts with standard deviation ``point_sigma_m`` against the prior.
    With ``prior_huber_k`` > 0 the prior counts under a Huber kernel on its Mahalanobis distance: a
    prediction the scan clearly refutes (a slipping wheel) loses its pull. ``details["T_scan_only"]`` is
    the pose the scan alone would give at the optimum (the prior's pull taken out, to first order).
    Correspondences are searched again only after the pose moved ``requery_m`` / ``requery_rad`` (or the
    gate shrank) since the last search.
    """
    point_info = 1.0 / point_sigma_m**2
    x = initial.as_vector().copy()
    threshold = max_correspondence_m
    H_icp = np.eye(3) * 1e-9
    converged = False
    it = 0
    residuals = np.zeros(0)
    weights = np.zeros(0)
    regulariser = np.eye(3) * 1e-9
    prior_mean = prior.mean.as_vector() if prior is not None else None
    w_prior = 1.0
    moved = np.empty_like(points)
    H_sum = np.zeros((3, 3))
    g_sum = np.zeros(3)
    x_query, threshold_query = x.copy(), threshold
    for it in range(1, iterations + 1):
        # New correspondences only when the pose or the gate moved since the last query (the k-d tree
        # query is most of an iteration's cost; near convergence the nearest lines do not change).
        if it <= 2 or _moved_since(x, x_query, requery_m, requery_rad) or threshold < 0.8 * threshold_query:
            px, py, nx, ny, nq = _matched_lines(local_map, points, x, threshold, max_correspondence_m, moved)
            x_query, threshold_query = x.copy(), threshold
            r = np.empty(px.size)
            w = np.empty(px.size)
        # Residuals, Cauchy weights and normal equations of the matched points (one compiled loop).
        point_to_line_step(px, py, nx, ny, nq, x[0], x[1], x[2], max(threshold / 3.0, 0.01), H_sum, g_sum, r, w)
        H_icp = H_sum + regulariser
        H = H_icp * point_info
        g = g_sum * point_info
        if prior is not None and prior_mean is not None:
            e = _wrapped_error(x, prior_mean)
            w_prior = _prior_weight(e, prior.information, prior_huber_k)
            H += w_prior * prior.information
            g += w_prior * (prior.information @ e)
        dx = -_solve3(H, g)
        x += dx
        residuals, weights = r, w
        if abs(dx[0]) + abs(dx[1]) < tolerance and abs(dx[2]) < tolerance and it >= 3:
            converged = True
            break
        if it >= 2:
            # Scalar maths in Python: numpy's sum/clip wrappers cost more than the sums themselves here.
            spread = math.sqrt(float(w @ (r * r)) / max(float(w.sum()), 1e-9))
            threshold = min(max(4.0 * spread, min_correspondence_m), threshold)
    free = x
    if prior is not None and prior_mean is not None:
        # Where the scan alone would have gone: one Gauss-Newton step from the fused optimum without the
        # prior's pull (its gradient there is the scan's, with the sign turned).
        e = _wrapped_error(x, prior_mean)
        free = x + _solve3(H_icp * point_info, w_prior * (prior.information @ e))
    return _match_result(x, free, H_icp, residuals, weights, points.shape[0], it, converged, min_correspondence_m)


def _moved_since(x: FloatArray, x_query: FloatArray, requery_m: float, requery_rad: float) -> bool:
    """Whether the pose (x, y, theta) moved more than ``requery_m`` / ``requery_rad`` from ``x_query``."""
    return bool(abs(x[0] - x_query[0]) + abs(x[1] - x_query[1]) > requery_m or abs(x[2] - x_query[2]) > requery_rad)


def _matched_lines(local_map: PointMap, points: FloatArray, x: FloatArray, threshold: float,
                   max_correspondence_m: float,
                   moved: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The points (current frame) with a map point within ``threshold`` at the pose ``x``, and that map point's
    line: (px, py, nx, ny, nq), nq the line's offset (normal·point). ``moved``: (N, 2) scratch for the moved
    points."""
    c, s = math.cos(x[2]), math.sin(x[2])
    grid = local_map.cell_grid(max_correspondence_m)
    nx_all, ny_all, nq_all = local_map.normal_columns()
    if grid.order.size > 0:  # one compiled loop: move, match, gather
        out = np.empty((5, points.shape[0]))
        k = matched_lines(points, c, s, float(x[0]), float(x[1]), local_map.points, *grid.kernel_args(),
                          min(threshold, grid.cell), nx_all, ny_all, nq_all, out)  # fmt: skip
        return out[0, :k], out[1, :k], out[2, :k], out[3, :k], out[4, :k]
    moved[:, 0] = c * points[:, 0] - s * points[:, 1] + x[0]
    moved[:, 1] = s * points[:, 0] + c * points[:, 1] + x[1]
    idx = local_map.nearest(moved, threshold, max_correspondence_m)
    ok = idx >= 0
    idx_ok = idx[ok]
    nx, ny, nq = nx_all[idx_ok], ny_all[idx_ok], nq_all[idx_ok]
    px, py = np.ascontiguousarray(points[ok, 0]), np.ascontiguousarray(points[ok, 1])
    return px, py, nx, ny, nq


def _wrapped_error(x: FloatArray, mean: FloatArray) -> FloatArray:
    """``x - mean`` (x, y, theta), the angle wrapped to [-pi, pi)."""
    e = x - mean
    e[2] = (e[2] + math.pi) % (2 * math.pi) - math.pi
    return e


def _prior_weight(e: FloatArray, information: FloatArray, huber_k: float) -> float:
    """The prior's weight at error ``e``: 1, or under a Huber kernel (``huber_k`` > 0) on its Mahalanobis
    distance."""
    if huber_k > 0.0:
        d = math.sqrt(max(float(e @ information @ e), 0.0))
        return 1.0 if d <= huber_k else huber_k / d
    return 1.0


def _match_result(x: FloatArray, free: FloatArray, H_icp: FloatArray, residuals: FloatArray, weights: FloatArray,
                  n: int, iterations: int, converged: bool, min_correspondence_m: float) -> MatchResult:
    """The MatchResult of the optimum ``x`` (see :func:`register_points`): the covariance from the scan's
    Hessian ``H_icp`` scaled by the residual variance, the inlier score, the degeneracy of the translation."""
    dof = max(float(weights.sum()) - 3.0, 1.0)
    sigma2 = max(float(weights @ (residuals * residuals)) / dof, 1e-6)
    cov = np.asarray(sigma2 * np.linalg.inv(H_icp), dtype=np.float64)
    inliers = int(np.count_nonzero(np.abs(residuals) < min_correspondence_m))
    score = inliers / n if n else 0.0
    eig, vec = np.linalg.eigh(H_icp[:2, :2] / max(n, 1))
    return MatchResult(
        T_ref_cur=SE2.from_vector(x),
        covariance=cov,
        iterations=iterations,
        converged=converged,
        method="slam2d.point_to_line",
        degenerate=bool(eig[0] < 0.05),
        score=float(score),
        residuals=residuals,
        details={"min_eigen": float(eig[0]), "inliers": inliers, "points": n, "sigma_m": math.sqrt(sigma2),
                 "weak_direction": (float(vec[0, 0]), float(vec[1, 0])), "T_scan_only": SE2.from_vector(free)},
    )


def _solve3(A: FloatArray, b: FloatArray) -> FloatArray:
    """Solve the symmetric 3x3 system ``A x = b`` by Cramer's rule (numpy's solver costs more in overhead)."""
    a00, a01, a02 = float(A[0, 0]), float(A[0, 1]), float(A[0, 2])
    a11, a12, a22 = float(A[1, 1]), float(A[1, 2]), float(A[2, 2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    if abs(det) < 1e-300:
        return np.asarray(np.linalg.lstsq(A, b, rcond=None)[0], dtype=np.float64)
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    return np.array(
        [
            (c00 * b0 + c01 * b1 + c02 * b2) / det,
            (c01 * b0 + c11 * b1 + c12 * b2) / det,
            (c02 * b0 + c12 * b1 + c22 * b2) / det,
        ]
    )
