"""A log-odds occupancy grid by ray casting (Moravec & Elfes 1985; Thrun et al., Probabilistic Robotics ch. 9).

Each beam marks the cells it crosses as free (sampled along the ray at 0.7 of the cell size, each
cell counted once per scan) and its end cell as occupied. The grid is rendered once, after the
pose graph has been optimised; the rays are cast by a compiled loop (``_kernels.cast_rays``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import SlamError
from lidarslam.slam2d._kernels import cast_rays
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
    offsets = np.concatenate([[0], np.cumsum([e.shape[0] for e in ends_all])]).astype(np.int64)
    cast_rays(
        log_odds,
        np.array([np.asarray(o, dtype=np.float64) for o in origins]).reshape(-1, 2),
        np.vstack(ends_all).reshape(-1, 2),
        offsets,
        float(lo[0]), float(lo[1]), res, width,
        config.log_odds_miss, config.log_odds_hit, config.log_odds_min, config.log_odds_max,
    )  # fmt: skip
    return OccupancyGrid(log_odds.reshape(height, width), res, (float(lo[0]), float(lo[1])))


def _clip_range(origin: FloatArray, ends: FloatArray, max_range_m: float) -> FloatArray:
    d = np.hypot(*(ends - origin).T) if ends.size else np.zeros(0)
    return ends[d <= max_range_m]
