"""The seed's accuracy metric: positional error of matched features after alignment.

Ren, Liu & He (2021) report "the average positional error of matched features" of each method's alignment.
To compare methods fairly the metric here is computed the same way for every method and independently of any
method's own correspondences:

1. extract the features of both scans with the project's extractor (:func:`extract_features`);
2. move the current scan's features into the reference frame by the method's ``T_ref_cur``;
3. associate, with fixed gates: each current corner to the nearest reference corner (within
   ``corner_gate_m``); each current line segment to the orientation-compatible reference segment nearest to it
   (shortest segment-to-segment distance within ``line_gate_m``, directions within ``angle_gate_deg``);
4. the errors are the corner-to-corner distances and, for each associated line, the distances to the
   reference segment's supporting line of the current segment at both ends of the stretch where the two
   segments overlap (segments of different lengths still compare, and a short reference piece is not
   extrapolated far beyond its end).

``mean_m`` and ``max_m`` are over all those errors; ``count`` says how many there were and
``matched_fraction`` which share of the current features found a partner (a method that fails badly leaves
its features unmatched, so read the error together with the fraction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import EvalError, ScanError
from lidarslam.geometry import SE2
from lidarslam.scan2d.features import FeatureSet, extract_features
from lidarslam.types.scan import LaserScan

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FeatureErrorConfig:
    """Association gates of the metric (metres, degrees); the same for every method."""

    corner_gate_m: float = 0.2
    line_gate_m: float = 0.2
    angle_gate_deg: float = 10.0


@dataclass(frozen=True)
class FeatureErrorResult:
    """mean_m / max_m: mean and max positional error (m) over ``count`` errors (corner distances and line
    endpoint distances); NaN when nothing was associated. corners / lines: associated features;
    matched_fraction: associated current features over all current features (NaN when there were none)."""

    mean_m: float
    max_m: float
    count: int
    corners: int
    lines: int
    matched_fraction: float
    errors_m: FloatArray


def _point_segment_distance(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distances between points p (..., 2) and segments a-b (..., 2), broadcast."""
    e = b - a
    ee = np.maximum(np.sum(e * e, axis=-1), 1e-300)
    s = np.clip(np.sum((p - a) * e, axis=-1) / ee, 0.0, 1.0)
    d = p - (a + s[..., None] * e)
    return np.asarray(np.sqrt(np.sum(d * d, axis=-1)), dtype=np.float64)


def segment_distances(cur: FloatArray, ref: FloatArray) -> FloatArray:
    """Shortest distances (Lc, Lr) between every current segment (Lc, 2, 2) and reference segment (Lr, 2, 2);
    0 where they cross."""
    c0, c1 = cur[:, None, 0, :], cur[:, None, 1, :]
    r0, r1 = ref[None, :, 0, :], ref[None, :, 1, :]
    d = np.minimum.reduce([
        _point_segment_distance(c0, r0, r1), _point_segment_distance(c1, r0, r1),
        _point_segment_distance(r0, c0, c1), _point_segment_distance(r1, c0, c1),
    ])  # fmt: skip

    def side(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
        ab, ap = b - a, p - a
        return np.asarray(ab[..., 0] * ap[..., 1] - ab[..., 1] * ap[..., 0])

    crosses = (side(c0, r0, r1) * side(c1, r0, r1) < 0.0) & (side(r0, c0, c1) * side(r1, c0, c1) < 0.0)
    return np.asarray(np.where(crosses, 0.0, d), dtype=np.float64)


def _overlap_offsets(cur: FloatArray, ref: FloatArray) -> FloatArray:
    """Distances (2K,) to each reference segment's line (K, 2, 2) of the two points of the current segment
    (K, 2, 2) that bound the stretch where both segments overlap along the reference line. Where the
    segments do not overlap (pieces of one wall side by side), the current endpoint nearest the reference
    segment is used twice."""
    a = ref[:, 0]
    length = np.maximum(np.hypot(*(ref[:, 1] - a).T), 1e-12)
    u = (ref[:, 1] - a) / length[:, None]
    n = np.column_stack((-u[:, 1], u[:, 0]))
    s0 = np.einsum("kj,kj->k", cur[:, 0] - a, u)
    s1 = np.einsum("kj,kj->k", cur[:, 1] - a, u)
    h0 = np.einsum("kj,kj->k", cur[:, 0] - a, n)
    h1 = np.einsum("kj,kj->k", cur[:, 1] - a, n)
    lo, hi = np.minimum(s0, s1), np.maximum(s0, s1)
    start, stop = np.maximum(lo, 0.0), np.minimum(hi, length)
    span = np.where(np.abs(s1 - s0) > 1e-12, s1 - s0, 1e-12)

    def offset_at(s: FloatArray) -> FloatArray:  # the current segment's offset where it projects to s
        return np.asarray(np.abs(h0 + (np.clip(s, lo, hi) - s0) / span * (h1 - h0)), dtype=np.float64)

    overlap = start <= stop
    nearest = np.where(np.abs(np.clip(s0, 0, length) - s0) < np.abs(np.clip(s1, 0, length) - s1), s0, s1)
    first = np.where(overlap, offset_at(start), offset_at(nearest))
    second = np.where(overlap, offset_at(stop), offset_at(nearest))
    return np.asarray(np.column_stack((first, second)).reshape(-1), dtype=np.float64)


def feature_error(
    ref: FeatureSet, cur: FeatureSet, T_ref_cur: SE2, config: FeatureErrorConfig | None = None
) -> FeatureErrorResult:
    """The seed's metric for features already extracted (each in its own scan's frame)."""
    cfg = config or FeatureErrorConfig()
    moved = cur.transformed(T_ref_cur)
    errors: list[FloatArray] = []
    n_corners = n_lines = 0
    if moved.corner_count and ref.corner_count:
        diff = moved.corner_points[:, None, :] - ref.corner_points[None, :, :]
        dist = np.sqrt(np.sum(diff * diff, axis=2)).min(axis=1)
        hit = dist <= cfg.corner_gate_m
        n_corners = int(np.count_nonzero(hit))
        errors.append(dist[hit])
    if moved.line_count and ref.line_count:
        dist = segment_distances(moved.line_endpoints, ref.line_endpoints)
        # lines are undirected here: the extractor orients each by its own scan's beam order
        dang = np.abs((moved.line_angles[:, None] - ref.line_angles[None, :] + math.pi / 2) % math.pi - math.pi / 2)
        dist = np.where(dang <= math.radians(cfg.angle_gate_deg), dist, np.inf)
        best = np.argmin(dist, axis=1)
        rows = np.arange(moved.line_count)
        hit = dist[rows, best] <= cfg.line_gate_m
        n_lines = int(np.count_nonzero(hit))
        if n_lines:
            errors.append(_overlap_offsets(moved.line_endpoints[hit], ref.line_endpoints[best[hit]]))
    all_err = np.concatenate(errors) if errors else np.zeros(0)
    total = moved.corner_count + moved.line_count
    return FeatureErrorResult(
        mean_m=float(np.mean(all_err)) if all_err.size else float("nan"),
        max_m=float(np.max(all_err)) if all_err.size else float("nan"),
        count=int(all_err.size),
        corners=n_corners,
        lines=n_lines,
        matched_fraction=(n_corners + n_lines) / total if total else float("nan"),
        errors_m=np.asarray(all_err, dtype=np.float64),
    )


def scan_feature_error(
    ref: LaserScan, cur: LaserScan, T_ref_cur: SE2, config: FeatureErrorConfig | None = None
) -> FeatureErrorResult:
    """The seed's metric for two scans: extract both scans' features, then :func:`feature_error`.
    Raises :class:`EvalError` when a scan has too few points for any feature."""
    try:
        ref_features, cur_features = extract_features(ref), extract_features(cur)
    except ScanError as err:
        raise EvalError(f"feature error: cannot extract features: {err}") from err
    return feature_error(ref_features, cur_features, T_ref_cur, config)
