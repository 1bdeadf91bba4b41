"""Edge lengths of a known polygon measured from aligned scan points (the seed's trapezoid experiment).

Several scans of an object (the trapezoidal platform) are aligned into one frame and merged, and its edges
are measured the way one would survey a real platform from such a cloud. What may be known is its
topology (which edge follows which) and a rough guess of where its vertices are, nothing more:

1. every merged point is assigned to the edge of the current polygon estimate it lies nearest (within a
   gate); the first estimate is the rough guess, every later one is the previous pass's measurement;
2. each edge's points (those projecting near the edge's ends left out, where the neighbouring wall's
   points mix in) get a robust total least-squares line: each point weighs 1 / sigma^2 of its offset
   across the wall (range noise along the beam, bearing noise across it, so a grazing return counts for
   what it is worth; returns beyond a grazing limit are left out), Huber-reweighted against outliers;
3. neighbouring fitted lines are intersected to give the measured vertices, and an edge's measured length
   is the distance between its two vertices.

The passes repeat until the vertices stop moving, so the result depends on the points alone, not on the
guess (nor on the true polygon): a misaligned scan shows as a blurred, shifted or tilted wall and a wrong
length. The measurement is the same for every matcher: it sees only the merged points, their ranges and
beam directions.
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
    """How the edges are measured (metres, degrees).

    gate_m: a point farther than this from every edge of the current polygon estimate is not assigned;
    first_gate_m / first_trim_m: the same and the end trim on the first pass, around the rough guess (whose
    vertices may be several centimetres off); end_trim_m: later passes leave out points projecting within
    this of an edge's measured ends (there the neighbouring wall's points mix in); min_points: edges with
    fewer points are reported as unmeasured (NaN); passes: assignment-and-fit rounds (the polygon estimate
    of one pass assigns the points of the next); huber_k: residuals beyond this many sigmas get Huber
    weights (robust TLS); irls_iterations: reweighting rounds of each fit.
    Per-point noise, when ranges and beam directions are given (see :func:`measure_polygon_edges`):
    range_sigma_rel (a fraction of the range) and range_sigma_floor_m along the beam, bearing_sigma_deg
    across it; returns hitting a wall at more than max_incidence_deg from its normal (grazing) are left out.
    """

    gate_m: float = 0.15
    first_gate_m: float = 0.25
    first_trim_m: float = 0.15
    end_trim_m: float = 0.03
    min_points: int = 8
    passes: int = 4
    huber_k: float = 3.0
    irls_iterations: int = 3
    range_sigma_rel: float = 0.01
    range_sigma_floor_m: float = 0.002
    bearing_sigma_deg: float = 0.13
    max_incidence_deg: float = 80.0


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


def fit_line_robust(
    points: NDArray[np.float64],
    sigma: NDArray[np.float64] | None,
    weights: NDArray[np.float64],
    *,
    huber_k: float,
    iterations: int,
) -> LineFit:
    """Total least-squares line through ``points`` (N, 2) weighing each 1 / sigma^2 (``sigma`` (N,) metres
    across the line; None: uniform, the scale from the residuals' median absolute deviation) times
    ``weights`` (N,), then Huber-reweighted ``iterations`` times: residuals beyond ``huber_k`` sigmas weigh
    ``huber_k / z``, so a few stray returns do not tilt the line."""
    base = weights if sigma is None else weights / np.maximum(sigma, 1e-9) ** 2
    fit = fit_line_tls(points, base)
    for _ in range(iterations):
        n = np.array([-fit.direction[1], fit.direction[0]])
        r = np.abs((points - fit.centroid) @ n)
        scale = sigma if sigma is not None else max(1.4826 * float(np.median(r)), 1e-12)
        z = r / scale
        huber = np.where(z <= huber_k, 1.0, huber_k / np.maximum(z, 1e-300))
        fit = fit_line_tls(points, base * huber)
    return fit


def _across_sigma(
    ranges: NDArray[np.float64], directions: NDArray[np.float64], normal: NDArray[np.float64],
    cfg: EdgeLengthConfig,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Noise sigma (N,) of returns across a wall of unit ``normal`` (2,), and the cosine (N,) of their
    incidence: range noise projects onto the normal by the cosine, bearing noise by the sine."""
    cos_i = np.abs(directions @ normal)
    sin_i = np.sqrt(np.maximum(1.0 - cos_i * cos_i, 0.0))
    s_range = np.hypot(cfg.range_sigma_floor_m, cfg.range_sigma_rel * ranges)
    s_bearing = ranges * np.radians(cfg.bearing_sigma_deg)
    return np.hypot(s_range * cos_i, s_bearing * sin_i), cos_i


def measure_polygon_edges(
    points: ArrayLike,
    polygon: ArrayLike,
    config: EdgeLengthConfig | None = None,
    *,
    weights: ArrayLike | None = None,
    ranges: ArrayLike | None = None,
    directions: ArrayLike | None = None,
    true_lengths_m: ArrayLike | None = None,
) -> EdgeLengthResult:
    """Measure every edge of a polygon from merged ``points`` (N, 2) metres (see the module docstring).

    polygon: (E >= 3, 2) the rough guess of the vertices, in the points' frame, in the order the edges
    follow each other (edge i runs from vertex i to vertex i+1); only the first pass's assignment uses it.
    weights: (N,) optional extra per-point weights. ranges (N,) metres and directions (N, 2) unit beam
    directions (sensor to point, same frame) give each point its noise across the wall it lies on; without
    them every point weighs the same. true_lengths_m: (E,) the lengths the errors are taken against (default:
    the polygon's own, for a guess that is the truth).
    """
    cfg = config or EdgeLengthConfig()
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
        raise EvalError(f"polygon needs (E>=3, 2) vertices, got shape {poly.shape}")
    if pts.shape[0] == 0:
        raise EvalError("no points to measure the polygon's edges from")
    n_pts, n_edges = pts.shape[0], poly.shape[0]
    wts = np.ones(n_pts) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if wts.shape[0] != n_pts:
        raise EvalError(f"{wts.shape[0]} weights given for {n_pts} points")
    if (ranges is None) != (directions is None):
        raise EvalError("ranges and directions go together (both or neither)")
    rng_m = np.full(n_pts, np.nan) if ranges is None else np.asarray(ranges, dtype=np.float64).reshape(-1)
    dirs = np.zeros((n_pts, 2)) if directions is None else np.asarray(directions, dtype=np.float64).reshape(-1, 2)
    if rng_m.shape[0] != n_pts or dirs.shape[0] != n_pts:
        raise EvalError(f"ranges / directions need {n_pts} entries, got {rng_m.shape[0]} / {dirs.shape[0]}")
    true_len = np.hypot(*(np.roll(poly, -1, axis=0) - poly).T)
    if true_lengths_m is not None:
        true_len = np.asarray(true_lengths_m, dtype=np.float64).reshape(-1)
        if true_len.shape[0] != n_edges or not np.all(true_len > 0.0):
            raise EvalError(f"true_lengths_m needs {n_edges} positive lengths, got {true_len.shape[0]}")
    finite = np.all(np.isfinite(pts), axis=1) & np.isfinite(wts) & (wts > 0.0)
    if ranges is not None:
        finite &= np.isfinite(rng_m) & (rng_m > 0.0) & np.all(np.isfinite(dirs), axis=1)
    pts, wts, rng_m, dirs = pts[finite], wts[finite], rng_m[finite], dirs[finite]

    estimate = poly.copy()
    vertices = np.full((n_edges, 2), np.nan)
    used = np.zeros(n_edges, dtype=np.int64)
    for p in range(max(cfg.passes, 1)):
        first = p == 0
        fits, used = _fit_edges(pts, wts, rng_m, dirs, estimate, ranges is not None, first, cfg)
        vertices = _vertices(fits)
        # the next pass assigns by this measurement, except where a vertex is undefined or implausibly far
        # from the guess (a misaligned cloud whose line caught a wall of the room would lock onto it): the
        # surveyor knows roughly where the platform is, so there the guess's vertex assigns
        known = np.all(np.isfinite(vertices), axis=1)
        known[known] = np.hypot(*(vertices[known] - poly[known]).T) <= cfg.first_gate_m
        nxt = np.where(known[:, None], vertices, poly)
        moved = float(np.max(np.abs(nxt - estimate)))
        estimate = nxt
        if not first and moved < 1e-5:
            break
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


def _fit_edges(
    pts: NDArray[np.float64], wts: NDArray[np.float64], ranges: NDArray[np.float64], dirs: NDArray[np.float64],
    estimate: NDArray[np.float64], have_noise: bool, first: bool, cfg: EdgeLengthConfig,
) -> tuple[list[LineFit | None], NDArray[np.int64]]:
    """One pass: assign the points to the edges of ``estimate`` (E, 2) and fit each edge's line."""
    n_edges = estimate.shape[0]
    gate, trim_m = (cfg.first_gate_m, cfg.first_trim_m) if first else (cfg.gate_m, cfg.end_trim_m)
    edge, s = assign_to_edges(pts, estimate, gate_m=gate)
    seg = np.roll(estimate, -1, axis=0) - estimate
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    max_cos = np.cos(np.radians(cfg.max_incidence_deg))
    fits: list[LineFit | None] = []
    used = np.zeros(n_edges, dtype=np.int64)
    for k in range(n_edges):
        trim = trim_m / max(float(lengths[k]), 1e-9)
        mine = np.flatnonzero((edge == k) & (s > trim) & (s < 1.0 - trim))
        sigma = None
        if have_noise and mine.size:
            normal = np.array([-seg[k, 1], seg[k, 0]]) / max(float(lengths[k]), 1e-12)
            sigma, cos_i = _across_sigma(ranges[mine], dirs[mine], normal, cfg)
            steep = cos_i >= max_cos  # grazing returns are left out
            mine, sigma = mine[steep], sigma[steep]
        used[k] = mine.size
        if mine.size < cfg.min_points:
            fits.append(None)
            continue
        fits.append(fit_line_robust(pts[mine], sigma, wts[mine], huber_k=cfg.huber_k, iterations=cfg.irls_iterations))
    return fits, used


def _vertices(fits: list[LineFit | None]) -> NDArray[np.float64]:
    """Vertex k where the lines of edges k-1 and k cross (NaN where either is missing or they are parallel)."""
    out = np.full((len(fits), 2), np.nan)
    for k in range(len(fits)):
        before, after = fits[k - 1], fits[k]
        if before is not None and after is not None:
            hit = intersect_lines(before, after)
            if hit is not None:
                out[k] = hit
    return out
