"""How consistent a 2D occupancy map is, without a reference: wall thickness, kept hits, occupied share.

A map built from poses that disagree draws each wall once per disagreeing pass: doubled, smeared or fanned
out, and the rays of a misplaced scan cross walls that other scans put there. Three figures show it without
any ground truth:

- **wall thickness**: for each occupied cell, the RMS distance of the occupied cells within ``radius_m`` to
  the line fitted through them (the square root of the smaller eigenvalue of their covariance, the 2D
  analogue of the mean plane variance of Razlaw et al. 2015, "Evaluation of registration methods for sparse
  3D laser scans"); the median over the map. A straight, single wall one cell thick measures well under a
  cell; the same wall doubled 20 cm apart about 10 cm. Copies further apart than ``radius_m``, and a map
  broken into rigid pieces whose walls are each straight, do not show in it.
- **kept hits** (with the end points): the share of the cells hit by beams that the grid still holds
  occupied. Where scans agree a wall stays a wall; where a misplaced scan's rays cross it, its cells are
  cleared: a ray-contradiction measure, in the spirit of Chandran-Ramesh & Newman's map-quality tests.
- **occupied share**: occupied cells over observed cells. A ghost wall that survives in the grid raises
  it; a map torn apart lowers it (misplaced rays clear walls and observe floor that is not there). It
  depends on the building too.

All three depend on the building and the sensor: compare maps of the same log, e.g. against the map drawn
at reference poses.

A ray-cast grid can hide a doubled wall: when a later pass sees the wall from a pose that puts it further
away, its rays cross the earlier copy and mark it free. The end points of the beams keep every copy, so
when they are given the thickness is measured on the cells they hit (``min_hits`` or more), not on the
grid's occupied cells; the occupied share stays the grid's, the map as drawn.

Computed with numpy and scipy's k-d tree, in about a second for a building.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from lidarslam.errors import EvalError


class GridLike(Protocol):
    """An occupancy grid: ``log_odds`` (H, W), row = y, column = x; 0 where nothing was observed."""

    @property
    def log_odds(self) -> NDArray[np.float32]: ...

    @property
    def resolution_m(self) -> float: ...

    @property
    def origin(self) -> tuple[float, float]: ...


@dataclass(frozen=True)
class MapConsistency:
    """Reference-free figures of one occupancy map (see the module docstring)."""

    known_cells: int
    observed_area_m2: float
    occupied_cells: int
    occupied_share: float
    hits_kept_share: float  # NaN without end points
    wall_thickness_m: float
    wall_thickness_p90_m: float
    cells_measured: int
    radius_m: float

    def summary(self) -> dict[str, float | int]:
        return {
            "known_cells": self.known_cells,
            "observed_area_m2": self.observed_area_m2,
            "occupied_cells": self.occupied_cells,
            "occupied_share": self.occupied_share,
            "hits_kept_share": self.hits_kept_share,
            "wall_thickness_m": self.wall_thickness_m,
            "wall_thickness_p90_m": self.wall_thickness_p90_m,
            "cells_measured": self.cells_measured,
            "radius_m": self.radius_m,
        }


def map_consistency(
    grid: GridLike,
    end_points: NDArray[np.float64] | None = None,
    *,
    radius_m: float = 0.3,
    min_neighbours: int = 6,
    max_neighbours: int = 32,
    occupied_log_odds: float = 0.0,
    min_hits: int = 2,
) -> MapConsistency:
    """Wall thickness (metres), kept hits and occupied share of ``grid``.

    A cell is occupied where its log-odds exceed ``occupied_log_odds`` and known where it is not 0. The
    thickness of an occupied cell uses its ``max_neighbours`` nearest occupied cells within ``radius_m``
    (itself included), and only cells with at least ``min_neighbours`` of them count (isolated returns
    have no wall to measure). ``end_points`` (N, 2) world metres, the beam end points the grid was built
    from: the thickness is then measured on the grid's cells that ``min_hits`` or more of them fall in, and
    ``hits_kept_share`` is the share of those cells the grid holds occupied.
    """
    log_odds = np.asarray(grid.log_odds)
    if log_odds.ndim != 2:
        raise EvalError(f"map_consistency needs a (H, W) grid, got shape {log_odds.shape}")
    known = int(np.count_nonzero(log_odds != 0.0))
    rows, cols = np.nonzero(log_odds > occupied_log_odds)
    occupied = int(rows.size)
    if known == 0:
        raise EvalError("map_consistency: the grid has no observed cell")
    res = float(grid.resolution_m)
    kept = float("nan")
    if end_points is not None:
        cells = np.floor((np.asarray(end_points, np.float64) - np.asarray(grid.origin)) / res).astype(np.int64)
        hit, count = np.unique(cells, axis=0, return_counts=True)
        cols, rows = hit[count >= min_hits].T
        inside = (rows >= 0) & (rows < log_odds.shape[0]) & (cols >= 0) & (cols < log_odds.shape[1])
        if inside.any():
            kept = float(np.mean(log_odds[rows[inside], cols[inside]] > occupied_log_odds))
    centres = np.column_stack((cols + 0.5, rows + 0.5)) * res
    thickness = wall_thickness(centres, radius_m=radius_m, min_neighbours=min_neighbours, max_neighbours=max_neighbours)
    return MapConsistency(
        known_cells=known,
        observed_area_m2=known * res * res,
        occupied_cells=occupied,
        occupied_share=occupied / known,
        hits_kept_share=kept,
        wall_thickness_m=float(np.median(thickness)) if thickness.size else float("nan"),
        wall_thickness_p90_m=float(np.percentile(thickness, 90)) if thickness.size else float("nan"),
        cells_measured=int(thickness.size),
        radius_m=radius_m,
    )


def wall_thickness(
    points: NDArray[np.float64], *, radius_m: float, min_neighbours: int, max_neighbours: int, chunk: int = 20_000
) -> NDArray[np.float64]:
    """(M,) RMS distance (metres) of each point's neighbourhood to its fitted line, for the M points of
    ``points`` (N, 2) metres with at least ``min_neighbours`` neighbours within ``radius_m``."""
    if points.shape[0] < min_neighbours:
        return np.zeros(0)
    tree = cKDTree(points)
    k = min(max_neighbours, points.shape[0])
    padded = np.vstack([points, np.full((1, 2), np.nan)])  # index N (no neighbour) gathers NaN
    out = []
    for start in range(0, points.shape[0], chunk):
        _, idx = tree.query(points[start : start + chunk], k=k, distance_upper_bound=radius_m)
        idx = np.asarray(idx).reshape(-1, k)
        nb = padded[idx]  # (C, k, 2)
        valid = ~np.isnan(nb[:, :, 0])
        count = valid.sum(axis=1)
        keep = count >= min_neighbours
        nb, valid, count = nb[keep], valid[keep], count[keep]
        centred = np.where(valid[:, :, None], nb - np.nanmean(nb, axis=1, keepdims=True), 0.0)
        sxx = (centred[:, :, 0] ** 2).sum(axis=1) / count
        syy = (centred[:, :, 1] ** 2).sum(axis=1) / count
        sxy = (centred[:, :, 0] * centred[:, :, 1]).sum(axis=1) / count
        # smaller eigenvalue of [[sxx, sxy], [sxy, syy]]
        minor = 0.5 * (sxx + syy) - np.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2)
        out.append(np.sqrt(np.maximum(minor, 0.0)))
    return np.concatenate(out)
