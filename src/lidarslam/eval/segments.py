"""Edge lengths of a known polygon measured from aligned scan points (the seed's trapezoid experiment).

Several scans of an object (the trapezoidal platform) are aligned into one frame and merged. Every merged
point is assigned to the polygon edge it lies nearest (within a gate), each edge's points get a total
least-squares line fit (points near the edge's ends are left out, where the neighbouring wall's points and
the corner's rounding would bias it), neighbouring fitted lines are intersected to give the measured
vertices, and the distance between an edge's two measured vertices is its measured length. The known polygon
is used only to tell which points belong to which edge; the lengths come from the points alone, so a
misaligned scan shows as a blurred, shifted or tilted wall and a wrong length.

The measurement is the same for every matcher: it sees only the merged points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lidarslam.errors import EvalError

# Neighbouring lines closer to parallel than this (sin of the angle) do not define a vertex.
_MIN_SIN_ANGLE = 0.05


@dataclass(frozen=True)
class EdgeLengthConfig:
    """gate_m: points farther than this from every edge are ignored (metres).
    end_trim_m: points projecting within this distance of an edge's ends are left out of its line fit.
    min_points: edges with fewer points are reported as unmeasured (NaN)."""

    gate_m: float = 0.15
    end_trim_m: float = 0.05
    min_points: int = 8


@dataclass(frozen=True)
class LineFit:
    """A total least-squares line: a point on it (2,), unit direction (2,), RMS orthogonal residual (m)."""

    centroid: NDArray[np.float64]
    direction: NDArray[np.float64]
    rms_m: float
    count: int


@dataclass(frozen=True)
class EdgeLengthResult:
    """measured_m, true_m, rel_err: (E,) per edge, edge i from vertex i to vertex i+1 of the polygon
    (NaN where the edge or a neighbour was not measured). mean_rel_err / max_rel_err are fractions (0.006 =
    0.6 %) over the measured edges; worst_edge is the index of the largest error (-1 when none measured).
    vertices: (E, 2) measured vertices (NaN where undefined); points_per_edge: (E,) points used per fit."""

    measured_m: NDArray[np.float64]
    true_m: NDArray[np.float64]
    rel_err: NDArray[np.float64]
    mean_rel_err: float
    max_rel_err: float
    worst_edge: int
    measured_count: int
    vertices: NDArray[np.float64]
    points_per_edge: NDArray[np.int64]


def fit_line_tls(points: ArrayLike, weights: ArrayLike | None = None) -> LineFit:
    """Total least-squares line through ``points`` (N >= 2, 2): the principal axis of their (weighted)
    scatter. ``weights`` (N,) > 0, e.g. 1 / sigma^2 of each point; uniform when None."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if p.shape[0] < 2:
        raise EvalError(f"a line fit needs at least 2 points, got {p.shape[0]}")
    wts = np.ones(p.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if wts.shape[0] != p.shape[0] or not np.all(wts > 0.0):
        raise EvalError(f"line fit weights must be {p.shape[0]} positive values")
    wsum = float(wts.sum())
    c = (wts[:, None] * p).sum(axis=0) / wsum
    q = p - c
    evals, evecs = np.linalg.eigh((wts[:, None] * q).T @ q)
    direction = evecs[:, 1]
    rms = float(np.sqrt(max(evals[0], 0.0) / wsum))
    return LineFit(centroid=c, direction=direction, rms_m=rms, count=int(p.shape[0]))


def intersect_lines(a: LineFit, b: LineFit) -> NDArray[np.float64] | None:
    """The point (2,) where two fitted lines cross, or None when they are nearly parallel."""
    d1, d2 = a.direction, b.direction
    cross = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(cross) < _MIN_SIN_ANGLE:
        return None
    w = b.centroid - a.centroid
    s = (w[0] * d2[1] - w[1] * d2[0]) / cross
    return np.asarray(a.centroid + s * d1, dtype=np.float64)


def assign_to_edges(
    points: NDArray[np.float64], polygon: NDArray[np.float64], *, gate_m: float
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """For each point (N, 2) the index of the nearest polygon edge (-1 beyond ``gate_m``) and its
    normalised position (N,) along that edge (0 at vertex i, 1 at vertex i+1)."""
    v0 = polygon
    e = np.roll(polygon, -1, axis=0) - v0  # (E, 2)
    ee = np.maximum(np.sum(e * e, axis=1), 1e-300)
    w = points[:, None, :] - v0[None, :, :]  # (N, E, 2)
    s = np.sum(w * e[None, :, :], axis=2) / ee[None, :]
    sc = np.clip(s, 0.0, 1.0)
    d = w - sc[:, :, None] * e[None, :, :]
    dist = np.sqrt(np.sum(d * d, axis=2))
    nearest = np.argmin(dist, axis=1)
    rows = np.arange(points.shape[0])
    edge = np.where(dist[rows, nearest] <= gate_m, nearest, -1).astype(np.int64)
    return edge, np.asarray(s[rows, nearest], dtype=np.float64)


def measure_polygon_edges(
    points: ArrayLike,
    polygon: ArrayLike,
    config: EdgeLengthConfig | None = None,
    *,
    weights: ArrayLike | None = None,
) -> EdgeLengthResult:
    """Measure every edge of ``polygon`` (E >= 3, 2) from merged ``points`` (N, 2), both in the same frame
    (metres). ``weights`` (N,): optional per-point weights of the line fits (e.g. 1 / range^2 for a sensor
    whose noise grows with range). See the module docstring for the method."""
    cfg = config or EdgeLengthConfig()
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
        raise EvalError(f"polygon needs (E>=3, 2) vertices, got shape {poly.shape}")
    if pts.shape[0] == 0:
        raise EvalError("no points to measure the polygon's edges from")
    wts = np.ones(pts.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if wts.shape[0] != pts.shape[0]:
        raise EvalError(f"{wts.shape[0]} weights given for {pts.shape[0]} points")
    finite = np.all(np.isfinite(pts), axis=1) & np.isfinite(wts) & (wts > 0.0)
    pts, wts = pts[finite], wts[finite]
    n_edges = poly.shape[0]
    true_len = np.hypot(*(np.roll(poly, -1, axis=0) - poly).T)
    edge, s = assign_to_edges(pts, poly, gate_m=cfg.gate_m)

    fits: list[LineFit | None] = []
    used = np.zeros(n_edges, dtype=np.int64)
    for k in range(n_edges):
        trim = cfg.end_trim_m / max(float(true_len[k]), 1e-9)
        mine = (edge == k) & (s > trim) & (s < 1.0 - trim)
        used[k] = int(np.count_nonzero(mine))
        fits.append(fit_line_tls(pts[mine], wts[mine]) if used[k] >= cfg.min_points else None)

    # vertex k joins edge k-1 and edge k
    vertices = np.full((n_edges, 2), np.nan)
    for k in range(n_edges):
        before, after = fits[k - 1], fits[k]
        if before is not None and after is not None:
            hit = intersect_lines(before, after)
            if hit is not None:
                vertices[k] = hit
    measured = np.hypot(*(np.roll(vertices, -1, axis=0) - vertices).T)
    rel = np.abs(measured - true_len) / true_len
    ok = np.isfinite(rel)
    count = int(np.count_nonzero(ok))
    return EdgeLengthResult(
        measured_m=measured,
        true_m=true_len,
        rel_err=rel,
        mean_rel_err=float(np.mean(rel[ok])) if count else float("nan"),
        max_rel_err=float(np.max(rel[ok])) if count else float("nan"),
        worst_edge=int(np.nanargmax(rel)) if count else -1,
        measured_count=count,
        vertices=vertices,
        points_per_edge=used,
    )
