"""The rasterised likelihood field of a reference point set, for correlative matching.

Olson, "Real-Time Correlative Scan Matching", ICRA 2009, section III: each cell of a fine grid
holds the log-likelihood ``-d² / (2 sigma²)`` of a return there, ``d`` the distance from the
cell's centre to the nearest reference point, clamped at a floor so that outliers cost a
constant. Max-pooled copies (cell ``c`` holds the maximum over cells ``c .. c + w - 1`` per
axis) bound the score of every translation inside a ``w x w`` block from above, which is what
makes the multi-resolution search exact.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import maximum_filter1d

from lidarslam.errors import MatchError

#: refuse tables larger than this many cells (a 60 M-cell float32 table is 240 MB)
MAX_CELLS = 60_000_000


def densify_polyline(points: NDArray[np.float64], step_m: float, max_segment_m: float) -> NDArray[np.float64]:
    """Points in scan order plus points every ``step_m`` along segments shorter than ``max_segment_m``."""
    seg = np.diff(points, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    fill = np.where(length <= max_segment_m, np.floor(length / step_m).astype(np.intp), 0)
    if fill.sum() == 0:
        return points
    owner = np.repeat(np.arange(seg.shape[0]), fill)
    # the fractions 1/(f+1) .. f/(f+1) along each filled segment
    first = np.cumsum(fill) - fill
    rank = np.arange(owner.size) - np.repeat(first, fill) + 1
    frac = rank / (fill[owner] + 1.0)
    extra = points[owner] + frac[:, None] * seg[owner]
    return np.vstack((points, extra))


def thin_to_cells(points: NDArray[np.float64], cell_m: float) -> NDArray[np.float64]:
    """The first point (in order) of each ``cell_m`` grid cell that holds any, order kept."""
    cells = np.floor(points / cell_m).astype(np.int64)
    key = cells[:, 0] * 4_000_003 + cells[:, 1]
    _, first = np.unique(key, return_index=True)
    return points[np.sort(first)]


class LikelihoodField:
    """Fine log-likelihood table of ``points`` (N, 2) metres, and its max-pooled levels.

    resolution_m: cell size; sigma_m: blur of each point; floor_sigmas: beyond this many sigmas
    the value is the floor ``-floor_sigmas² / 2``. Cell (i, j) covers
    ``origin + [i, i + 1) x [j, j + 1) * resolution_m``.
    """

    def __init__(self, points: NDArray[np.float64], resolution_m: float, sigma_m: float, floor_sigmas: float) -> None:
        self.resolution_m = res = float(resolution_m)
        self.floor = -0.5 * floor_sigmas**2
        radius = math.ceil(floor_sigmas * sigma_m / res)
        margin = radius + 2
        lo = points.min(axis=0)
        self.origin = lo - margin * res
        shape = np.ceil((points.max(axis=0) - lo) / res).astype(np.intp) + 2 * margin + 1
        self.shape = (int(shape[0]), int(shape[1]))
        if self.shape[0] * self.shape[1] > MAX_CELLS:
            raise MatchError(
                f"csm reference spans {self.shape[0]} x {self.shape[1]} cells at {res} m: too large a table"
            )
        self.fine = self._splat(points, radius, 0.5 / sigma_m**2)
        # max-pooled tables by block width, built on first use (wide windows use more levels)
        self._tables: dict[int, NDArray[np.float32]] = {1: self.fine.ravel()}

    def _splat(self, points: NDArray[np.float64], radius: int, inv2s2: float) -> NDArray[np.float32]:
        """The fine table: the best log-likelihood any point gives each cell."""
        res = self.resolution_m
        table = np.full(self.shape, self.floor, dtype=np.float32)
        cell = np.floor((points - self.origin) / res).astype(np.intp)
        off = np.arange(-radius, radius + 1)
        # separable: the squared distance to a cell is dx² + dy², each (N, 2r+1)
        ix = cell[:, 0, None] + off[None, :]
        iy = cell[:, 1, None] + off[None, :]
        dx2 = ((self.origin[0] + (ix + 0.5) * res - points[:, 0, None]) ** 2 * inv2s2).astype(np.float32)
        dy2 = ((self.origin[1] + (iy + 0.5) * res - points[:, 1, None]) ** 2 * inv2s2).astype(np.float32)
        value = np.maximum(-(dx2[:, :, None] + dy2[:, None, :]), np.float32(self.floor))
        flat = ix[:, :, None] * self.shape[1] + iy[:, None, :]
        np.maximum.at(table.ravel(), flat.ravel(), value.ravel())
        return table

    def table(self, width: int) -> NDArray[np.float32]:
        """Flat table whose cell c holds the maximum of the fine table over cells c .. c + width - 1."""
        if width not in self._tables:
            # pool from the widest cached level that divides the width: with width = f * v,
            # max over [c, c + w) = max over k < f of T_v[c + k v], per axis (no extra levels)
            v = max(w for w in self._tables if width % w == 0)
            if v < width and width // v <= 8:
                f = width // v
                src = self._tables[v].reshape(self.shape)
                rows = src.copy()
                for k in range(1, f):
                    np.maximum(rows[: -k * v], src[k * v :], out=rows[: -k * v])
                grid = rows.copy()
                for k in range(1, f):
                    np.maximum(grid[:, : -k * v], rows[:, k * v :], out=grid[:, : -k * v])
            else:
                grid = maximum_filter1d(self.fine, size=width, axis=0, origin=-(width // 2), mode="nearest")
                grid = maximum_filter1d(grid, size=width, axis=1, origin=-(width // 2), mode="nearest")
            self._tables[width] = grid.ravel()
        return self._tables[width]

    def cells(
        self, points: NDArray[np.float64], thetas: NDArray[np.float64], t0: NDArray[np.float64]
    ) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """Fine cell (ix, iy), each (T, M), of ``points`` (M, 2) rotated by each of ``thetas`` then moved by t0."""
        c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
        px = c * points[None, :, 0] - s * points[None, :, 1] + (t0[0] - self.origin[0])
        py = s * points[None, :, 0] + c * points[None, :, 1] + (t0[1] - self.origin[1])
        inv = 1.0 / self.resolution_m
        return np.floor(px * inv).astype(np.intp), np.floor(py * inv).astype(np.intp)

    def scores(
        self,
        flat: NDArray[np.float32],
        ix: NDArray[np.intp],
        iy: NDArray[np.intp],
        ox: NDArray[np.int_],
        oy: NDArray[np.int_],
    ) -> NDArray[np.float64]:
        """Scores (B, A, C) of B rotated point sets at cell offsets, summed over one table.

        ix, iy: (B, M) fine cells of the points; ox (B, A) or (A,), oy (B, C) or (C,): offsets
        in cells. Cells off the table read its border, which is at the floor (or bounds it).
        The points are the last (contiguous) axis so that the gather and the sum stream.
        """
        nx, ny = self.shape
        ox2 = np.broadcast_to(ox, (ix.shape[0], np.shape(ox)[-1]))
        oy2 = np.broadcast_to(oy, (iy.shape[0], np.shape(oy)[-1]))
        gx = (np.clip(ix[:, None, :] + ox2[:, :, None], 0, nx - 1) * ny).astype(np.int32)
        gy = np.clip(iy[:, None, :] + oy2[:, :, None], 0, ny - 1).astype(np.int32)
        vals = flat[gx[:, :, None, :] + gy[:, None, :, :]]
        return np.asarray(vals.sum(axis=3, dtype=np.float32), dtype=np.float64)

    def values_at(self, ix: NDArray[np.intp], iy: NDArray[np.intp]) -> NDArray[np.float32]:
        """Fine-table values at cells (K,), clipped onto the table."""
        nx, ny = self.shape
        return self.fine[np.clip(ix, 0, nx - 1), np.clip(iy, 0, ny - 1)]

    def interpolate(
        self, points: NDArray[np.float64], *, with_gradient: bool = True
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Bicubic (Catmull-Rom) log-likelihood L (K,) at points (K, 2) and its gradient (K, 2) per metre.

        Cubic convolution reproduces quadratics, so near a wall (where L = -d²/2σ²) it follows
        the field between cell centres, where nearest-cell lookups or bilinear interpolation
        (piecewise linear along each axis) cannot resolve a sub-cell optimum.
        """
        res = self.resolution_m
        nx, ny = self.shape
        u = (points - self.origin) / res - 0.5  # cell centres at integer u
        base = np.floor(u).astype(np.intp)
        t = u - base
        wx, dwx = _catmull_rom(t[:, 0])
        wy, dwy = _catmull_rom(t[:, 1])
        ix = np.clip(base[:, 0, None] + np.arange(-1, 3), 0, nx - 1) * ny  # (K, 4)
        iy = np.clip(base[:, 1, None] + np.arange(-1, 3), 0, ny - 1)
        patch = self._tables[1][ix[:, :, None] + iy[:, None, :]].astype(np.float64)  # (K, 4, 4)
        along_y = (patch * wy[:, None, :]).sum(axis=2)  # (K, 4) interpolated in y
        value = (wx * along_y).sum(axis=1)
        if not with_gradient:
            return value, np.zeros((0, 2))
        gx = (dwx * along_y).sum(axis=1) / res
        gy = (wx * (patch * dwy[:, None, :]).sum(axis=2)).sum(axis=1) / res
        return value, np.column_stack((gx, gy))


def _catmull_rom(t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weights (K, 4) of samples -1, 0, 1, 2 at fractions t (K,) in [0, 1), and their derivatives."""
    t2 = t * t
    t3 = t2 * t
    w = np.empty((t.size, 4))
    w[:, 0] = 0.5 * (-t3 + 2.0 * t2 - t)
    w[:, 1] = 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0)
    w[:, 2] = 0.5 * (-3.0 * t3 + 4.0 * t2 + t)
    w[:, 3] = 0.5 * (t3 - t2)
    dw = np.empty((t.size, 4))
    dw[:, 0] = 0.5 * (-3.0 * t2 + 4.0 * t - 1.0)
    dw[:, 1] = 0.5 * (9.0 * t2 - 10.0 * t)
    dw[:, 2] = 0.5 * (-9.0 * t2 + 8.0 * t + 1.0)
    dw[:, 3] = 0.5 * (3.0 * t2 - 2.0 * t)
    return w, dw
