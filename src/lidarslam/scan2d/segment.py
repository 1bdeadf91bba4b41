"""Segmentation of one ordered 2D scan into straight pieces.

Three vectorised steps, after Ren, Liu & He (2021, J. Shaanxi Univ. Sci. Technol. 39(3)):

1. **Breakpoints** (Borges & Aldon 2004, adaptive breakpoint detector): two consecutive returns belong to
   different objects when their distance exceeds ``r * sin(dphi) / sin(lambda - dphi) + 3 sigma(r)``,
   the gap a surface seen at the grazing incidence ``lambda`` would leave, plus the range noise.
2. **Slope differences**: inside a cluster, the change of direction between the chord arriving at a point
   and the chord leaving it; a run of changes beyond a threshold marks a corner at its strongest point.
   Chords span a minimum length (growing with range) so that range noise does not drown the slope.
3. **Split and merge** refinement: a piece whose farthest point lies too far from its total-least-squares
   line is split there; neighbouring pieces on the same line are merged.

Every step works on whole arrays: per-segment sums come from prefix sums, so segments are ``[start, end)``
index ranges into the scan's points. The per-point loops of steps 1 and 2 run compiled
(:mod:`lidarslam.scan2d._segment_kernels`); the numpy functions here are their reference definitions.
The noise level ``sigma(r) = hypot(floor, rel * r)`` is estimated from the scan itself (second
differences of the ranges), so one set of defaults serves a SICK, a Hokuyo and a 1 %-noise RPLIDAR.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import maximum_filter1d

from lidarslam.errors import ScanError
from lidarslam.scan2d import _segment_kernels as kernels

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


@dataclass(frozen=True)
class SegmentConfig:
    """Parameters of the segmentation (lengths in metres, angles in degrees)."""

    breakpoint_lambda_deg: float = 10.0  # grazing incidence angle still taken as one surface
    max_gap_beams: float = 4.0  # a run of missing beams wider than this many steps breaks a cluster
    noise_floor_m: float = 0.008  # range noise floor; the relative part is estimated from the scan
    noise_rel_min: float = 0.0015
    noise_rel_max: float = 0.03
    chord_min_m: float = 0.08  # chords for the slope difference span at least this long ...
    chord_noise_factor: float = 12.0  # ... and this many noise sigmas
    chord_max_points: int = 40
    corner_threshold_deg: float = 35.0  # slope difference marking a corner
    split_rms_sigma: float = 1.4  # a piece fitting worse than this many noise sigmas is checked for a split ...
    split_sigma: float = 4.0  # ... where a point lies this many sigmas off its line
    split_passes: int = 3
    merge_angle_deg: float = 4.0  # neighbouring pieces closer in direction than this ...
    merge_sigma: float = 2.0  # ... whose joint fit stays within this many sigmas are merged
    min_points: int = 5  # a piece with fewer points is not a line


@dataclass(frozen=True)
class LineMoments:
    """Total-least-squares lines of index ranges, all at once (from prefix sums).

    centroid: (S, 2); angle: (S,) direction in [-pi/2, pi/2); rms: (S,) orthogonal RMS residual, metres;
    counts: (S,) points in each range.
    """

    centroid: FloatArray
    angle: FloatArray
    rms: FloatArray
    counts: IntArray


@dataclass(frozen=True)
class Segmentation:
    """Pieces of one ordered scan.

    points: (N, 2) metres, sensor frame, in beam order (after wrapping a 360° scan at its widest break).
    starts, ends: (S,) indices into ``points``, each piece is ``points[start:end]``.
    clusters: (S,) the breakpoint-delimited cluster each piece belongs to (pieces of one cluster touch).
    sigma: (N,) metres, the estimated range noise at each point.
    tangents: (N, 2) the local direction of the scan at each point (from its previous to its next point in
        the cluster), not normalised; zero for an isolated point.
    bearings: (N,) radians, each point's beam angle in the sensor frame.
    lines: the total-least-squares lines of the pieces (:func:`fit_lines` of them).
    """

    points: FloatArray
    starts: IntArray
    ends: IntArray
    clusters: IntArray
    sigma: FloatArray
    tangents: FloatArray
    bearings: FloatArray
    lines: LineMoments | None = None

    @property
    def count(self) -> int:
        return int(self.starts.size)


def prefix_moments(points: FloatArray) -> FloatArray:
    """(N + 1, 5) prefix sums of x, y, xx, xy, yy, centred on the points' mean for accuracy."""
    x = points[:, 0]
    y = points[:, 1]
    cols = np.empty((points.shape[0] + 1, 5))
    cols[0] = 0.0
    body = cols[1:]
    body[:, 0] = x
    body[:, 1] = y
    np.multiply(x, x, out=body[:, 2])
    np.multiply(x, y, out=body[:, 3])
    np.multiply(y, y, out=body[:, 4])
    np.cumsum(body, axis=0, out=body)
    return cols


def fit_lines(prefix: FloatArray, starts: IntArray, ends: IntArray) -> LineMoments:
    """Total-least-squares lines of ``points[start:end]`` for every range, from :func:`prefix_moments`."""
    s = prefix[ends] - prefix[starts]
    n = (ends - starts).astype(np.float64)
    inv = 1.0 / np.maximum(n, 1.0)
    mx = s[:, 0] * inv
    my = s[:, 1] * inv
    cxx = s[:, 2] * inv - mx * mx
    cxy = s[:, 3] * inv - mx * my
    cyy = s[:, 4] * inv - my * my
    half = 0.5 * (cxx - cyy)
    lam_min = 0.5 * (cxx + cyy) - np.hypot(half, cxy)
    angle = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)
    return LineMoments(
        centroid=np.column_stack((mx, my)),
        angle=angle,
        rms=np.sqrt(np.maximum(lam_min, 0.0)),
        counts=(ends - starts).astype(np.intp),
    )


def estimate_noise(ranges: FloatArray, config: SegmentConfig) -> FloatArray:
    """(N,) range noise sigma in metres: ``hypot(floor, rel * r)``, ``rel`` from the scan's second differences."""
    if ranges.size < 5:
        rel = config.noise_rel_min
    else:
        d2 = np.abs(ranges[:-2] - 2.0 * ranges[1:-1] + ranges[2:]) / ranges[1:-1]
        # MAD of a second difference of white noise is 0.6745 * sqrt(6) sigma
        rel = float(np.median(d2)) / (0.6745 * math.sqrt(6.0))
        rel = min(max(rel, config.noise_rel_min), config.noise_rel_max)
    return np.hypot(config.noise_floor_m, rel * ranges)


def breakpoint_mask(
    points: FloatArray, ranges: FloatArray, bearings: FloatArray, sigma: FloatArray, step: float,
    config: SegmentConfig,
) -> NDArray[np.bool_]:
    """(N - 1,) True where a break separates point i from point i + 1 (adaptive breakpoint detector).

    step: the scan's angular step between beams, radians.
    """
    diff = points[1:] - points[:-1]
    gap = np.hypot(diff[:, 0], diff[:, 1])
    dphi = np.abs(bearings[1:] - bearings[:-1])
    dphi = np.minimum(dphi, 2.0 * math.pi - dphi)
    lam = math.radians(config.breakpoint_lambda_deg)
    safe = np.minimum(dphi, 0.5 * lam)
    r = np.minimum(ranges[1:], ranges[:-1])
    d_max = r * np.sin(safe) / np.sin(lam - safe) + 3.0 * np.maximum(sigma[1:], sigma[:-1])
    return (gap > d_max) | (dphi > config.max_gap_beams * max(step, 1e-9))


def slope_differences(
    points: FloatArray, ranges: FloatArray, sigma: FloatArray, first: IntArray, last: IntArray, step: float,
    config: SegmentConfig,
) -> tuple[FloatArray, IntArray, FloatArray]:
    """(N,) radians: the turn between the chord into and the chord out of each point (0 at cluster ends).

    first / last: (N,) index of the first / last point of each point's cluster.
    Also returns the (N,) chord lengths in points and the (N, 2) local tangents (not normalised).
    """
    chord = np.maximum(config.chord_min_m, config.chord_noise_factor * sigma)
    spacing = np.maximum(ranges * step, 1e-6)
    k = np.clip(np.ceil(chord / spacing), 1, config.chord_max_points).astype(np.intp)
    idx = np.arange(points.shape[0])
    back = np.maximum(idx - k, first)
    fwd = np.minimum(idx + k, last)
    b = points - points[back]
    f = points[fwd] - points
    cross = b[:, 0] * f[:, 1] - b[:, 1] * f[:, 0]
    dot = b[:, 0] * f[:, 0] + b[:, 1] * f[:, 1]
    # at a cluster's ends a chord is empty and arctan2(0, 0) = 0: no turn there
    tangents = points[np.minimum(idx + 1, last)] - points[np.maximum(idx - 1, first)]
    return np.abs(np.arctan2(cross, dot)), k, tangents


def corner_points(turn: FloatArray, k: IntArray, threshold: float) -> IntArray:
    """Points whose turn exceeds ``threshold`` and is the largest within a chord's reach."""
    cand = turn > threshold
    if not cand.any():
        return np.zeros(0, dtype=np.intp)
    kc = k[cand]
    reach = int(kc.sum()) // kc.size
    peak = maximum_filter1d(turn, 2 * reach + 1, mode="constant")
    return np.flatnonzero(cand & (turn >= peak))


def segment_points(
    points: FloatArray,
    config: SegmentConfig | None = None,
    *,
    bearings: FloatArray | None = None,
    step: float | None = None,
) -> Segmentation:
    """Cut ordered scan points (N, 2), metres in the sensor frame, into straight pieces.

    bearings: (N,) beam angles in radians; computed from the points when omitted.
    step: the angle between neighbouring beams, radians; the median bearing step when omitted.
    Raises :class:`ScanError` when the points are not (N, 2) finite values or fewer than a line needs.
    """
    cfg = config or SegmentConfig()
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ScanError(f"segment_points needs (N, 2) points, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ScanError("segment_points: points contain NaN or inf")
    if pts.shape[0] < cfg.min_points:
        raise ScanError(f"scan has {pts.shape[0]} valid points; a line needs at least {cfg.min_points}")
    bear = np.arctan2(pts[:, 1], pts[:, 0]) if bearings is None else np.ascontiguousarray(bearings, dtype=np.float64)
    if step is None:
        dphi = np.abs(np.diff(bear))
        step = float(np.median(np.minimum(dphi, 2.0 * math.pi - dphi))) if dphi.size else 0.0
    # one compiled pass: estimate_noise, breakpoint_mask, _wrap_full_turn, slope_differences with
    # corner_points, then split and merge (the numpy functions here define what it computes)
    pts, bear, sigma, tangents, starts, ends, clusters, centroid, angle, rms = kernels.segment_scan(
        pts, bear, step, cfg.noise_floor_m, cfg.noise_rel_min, cfg.noise_rel_max,
        math.radians(cfg.breakpoint_lambda_deg), cfg.max_gap_beams, cfg.chord_min_m, cfg.chord_noise_factor,
        cfg.chord_max_points, math.radians(cfg.corner_threshold_deg), cfg.min_points, cfg.split_rms_sigma,
        cfg.split_sigma, cfg.split_passes, math.radians(cfg.merge_angle_deg), cfg.merge_sigma,
    )
    lines = LineMoments(centroid=centroid, angle=angle, rms=rms, counts=ends - starts)
    return Segmentation(pts, starts, ends, clusters, sigma, tangents, bear, lines)


def _wrap_full_turn(
    pts: FloatArray, ranges: FloatArray, bear: FloatArray, sigma: FloatArray, breaks: NDArray[np.bool_],
    step: float, cfg: SegmentConfig,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
    """For a scan covering a full turn, start it at a break so no surface is cut at the seam."""
    if pts.shape[0] < 3 or not breaks.any():
        return pts, ranges, bear, sigma, breaks
    seam = bear[0] - bear[-1]
    seam = abs((seam + math.pi) % (2.0 * math.pi) - math.pi)
    if seam > cfg.max_gap_beams * step:
        return pts, ranges, bear, sigma, breaks
    # the breakpoint test of breakpoint_mask across the seam, on scalars
    lam = math.radians(cfg.breakpoint_lambda_deg)
    safe = min(seam, 0.5 * lam)
    d_max = min(ranges[0], ranges[-1]) * math.sin(safe) / math.sin(lam - safe) + 3.0 * max(sigma[0], sigma[-1])
    if math.hypot(pts[0, 0] - pts[-1, 0], pts[0, 1] - pts[-1, 1]) > d_max:
        return pts, ranges, bear, sigma, breaks
    shift = int(np.flatnonzero(breaks)[0]) + 1
    roll = np.concatenate((np.arange(shift, pts.shape[0]), np.arange(shift)))
    new_breaks = np.concatenate((breaks[shift:], [False], breaks[: shift - 1]))
    return pts[roll], ranges[roll], bear[roll], sigma[roll], new_breaks
