"""A log-odds occupancy grid by ray casting (Moravec & Elfes 1985; Thrun et al., Probabilistic Robotics ch. 9).

Each beam marks the cells it crosses as free (sampled along the ray at 0.7 of the cell size, each
cell counted once per scan) and its end cell as occupied. The grid is rendered once, after the
pose graph has been optimised.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import SlamError
from lidarslam.slam2d.config import GridConfig

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class OccupancyGrid:
    """log_odds: (H, W) float32, row = y index, column = x index; cell (0, 0) has its lower-left corner at origin.

    resolution_m: cell size in metres. origin: (x, y) metres of the lower-left corner of cell (0, 0).
    """

    log_odds: NDArray[np.float32]
    resolution_m: float
    origin: tuple[float, float]

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.log_odds.shape[0]), int(self.log_odds.shape[1]))

    def probabilities(self) -> FloatArray:
        """(H, W) occupancy probability in [0, 1]; 0.5 where nothing was observed."""
        return np.asarray(1.0 / (1.0 + np.exp(-self.log_odds.astype(np.float64))), dtype=np.float64)

    def observed(self) -> NDArray[np.bool_]:
        return np.asarray(self.log_odds != 0.0)

    def cell_of(self, points: FloatArray) -> NDArray[np.int64]:
        """(N, 2) integer (row, col) of world points (N, 2) metres."""
        p = np.asarray(points, dtype=np.float64)
        col = np.floor((p[:, 0] - self.origin[0]) / self.resolution_m).astype(np.int64)
        row = np.floor((p[:, 1] - self.origin[1]) / self.resolution_m).astype(np.int64)
        return np.column_stack((row, col))


def build_occupancy_grid(
    origins: Sequence[FloatArray], clouds: Sequence[FloatArray], config: GridConfig
) -> OccupancyGrid:
    """Grid of scans: ``origins[k]`` (2,) sensor position and ``clouds[k]`` (N_k, 2) beam end points, world metres."""
    if len(origins) != len(clouds) or not clouds:
        raise SlamError(f"occupancy grid needs one origin per scan, got {len(origins)} origins, {len(clouds)} scans")
    res = config.resolution_m
    ends_all = [
        _clip_range(np.asarray(o, float), np.asarray(c, float), config.max_range_m)
        for o, c in zip(origins, clouds, strict=True)
    ]
    stacked = np.vstack([np.vstack([e, o[None, :]]) for e, o in zip(ends_all, origins, strict=True)])
    lo = stacked.min(axis=0) - config.margin_m
    hi = stacked.max(axis=0) + config.margin_m
    width = int(np.ceil((hi[0] - lo[0]) / res)) + 1
    height = int(np.ceil((hi[1] - lo[1]) / res)) + 1
    if width * height > 200_000_000:
        raise SlamError(f"occupancy grid of {width} x {height} cells is too large; raise grid.resolution_m")
    log_odds = np.zeros(height * width, dtype=np.float32)
    for origin, ends in zip(origins, ends_all, strict=True):
        if ends.shape[0] == 0:
            continue
        o = np.asarray(origin, dtype=np.float64)
        free, hit = _ray_cells(o, ends, lo, res, width)
        log_odds[free] += np.float32(config.log_odds_miss)
        log_odds[hit] += np.float32(config.log_odds_hit)
        np.clip(log_odds, config.log_odds_min, config.log_odds_max, out=log_odds)
    return OccupancyGrid(log_odds.reshape(height, width), res, (float(lo[0]), float(lo[1])))


def _clip_range(origin: FloatArray, ends: FloatArray, max_range_m: float) -> FloatArray:
    d = np.hypot(*(ends - origin).T) if ends.size else np.zeros(0)
    return ends[d <= max_range_m]


def _ray_cells(
    origin: FloatArray, ends: FloatArray, lo: FloatArray, res: float, width: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Flat indices of the free cells (once each, end cells excluded) and the hit cells of one scan."""
    vec = ends - origin
    length = np.hypot(vec[:, 0], vec[:, 1])
    steps = np.maximum(np.ceil(length / (0.7 * res)).astype(np.int64), 1)
    total = int(steps.sum())
    ray = np.repeat(np.arange(ends.shape[0]), steps)
    start = np.cumsum(steps) - steps
    t = (np.arange(total) - start[ray]) / steps[ray]
    samples = origin + vec[ray] * t[:, None]
    cells = np.floor((samples - lo) / res).astype(np.int64)
    flat = cells[:, 1] * width + cells[:, 0]
    hit_cells = np.floor((ends - lo) / res).astype(np.int64)
    hit = np.unique(hit_cells[:, 1] * width + hit_cells[:, 0])
    free = np.unique(flat)
    free = free[~np.isin(free, hit, assume_unique=True)]
    return free, hit
