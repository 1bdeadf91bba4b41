"""Line and corner features of a 2D scan, typed and weighted by reliability.

After Ren, Liu & He (2021): the scan is cut into straight pieces (:mod:`lidarslam.scan2d.segment`), each
piece gets a total-least-squares line whose endpoints are the extreme points projected onto it; where two
lines of neighbouring pieces meet at a clear angle near their shared end, a corner. Long, well-fitted walls
with many points weigh more; a corner weighs what its two walls do. Features below ``min_weight`` are
dropped before matching.

A :class:`FeatureSet` stores everything as arrays so matchers work on all features at once; a reference set
may be the union of several scans' features (:meth:`FeatureSet.concat`) for scan-to-map matching.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ScanError
from lidarslam.geometry import SE2
from lidarslam.scan2d import _segment_kernels as kernels
from lidarslam.scan2d.segment import SegmentConfig, segment_points
from lidarslam.types.scan import LaserScan

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


@dataclass(frozen=True)
class FeatureConfig:
    """Feature extraction parameters (metres, degrees)."""

    segment: SegmentConfig = field(default_factory=SegmentConfig)
    min_line_points: int = 6
    min_line_length_m: float = 0.12
    max_line_rms_sigma: float = 3.0  # a piece fitting worse than this many noise sigmas is not a line
    length_scale_m: float = 0.8  # weight factor 1 - exp(-length / scale)
    count_scale: float = 8.0  # weight factor 1 - exp(-points / scale)
    rms_scale_m: float = 0.04  # weight factor 1 / (1 + (rms / scale)^2): a well-fitted wall weighs more
    corner_min_angle_deg: float = 30.0  # lines meeting closer to parallel (or antiparallel) make no corner
    corner_max_gap_m: float = 0.15  # the intersection lies within this of both lines' shared ends ...
    corner_gap_spacing: float = 4.0  # ... plus this many beam spacings there
    min_weight: float = 0.1  # features lighter than this are dropped


@dataclass(frozen=True)
class LineFeature:
    """One line segment: endpoints (2, 2) metres, direction angle rad, length m, RMS residual m."""

    endpoints: FloatArray
    angle: float
    length_m: float
    rms_m: float
    points: int
    weight: float


@dataclass(frozen=True)
class CornerFeature:
    """Where two lines meet: point (2,) metres, the two line indices, the angle between them (rad)."""

    point: FloatArray
    lines: tuple[int, int]
    angle: float
    weight: float


def _empty_f(*shape: int) -> FloatArray:
    return np.zeros(shape, dtype=np.float64)


@dataclass(frozen=True)
class FeatureSet:
    """Lines and corners of one scan (or a union of scans), in one frame.

    line_endpoints: (L, 2, 2) metres, [line, end, xy]; end 0 comes first in beam order.
    line_angles: (L,) direction of end 0 -> end 1, radians.
    line_lengths: (L,) metres; line_rms: (L,) RMS orthogonal fit residual, metres;
    line_counts: (L,) points fitted; line_weights: (L,) reliability in (0, 1].
    corner_points: (C, 2) metres; corner_lines: (C, 2) indices into the lines (-1 once a line is dropped);
    corner_angles: (C,) angle between the two lines in (0, pi), radians; corner_weights: (C,) in (0, 1].
    points / normals: (P, 2) the scan's valid points and unit normals (zero where unknown), for a final
        point-level refinement; bearings: (P,) their beam angles in the sensor frame, ascending;
        point_sigma: (P,) metres, the estimated range noise of each point;
        origin: the sensor's pose in this set's frame (None for a union of several scans).
    """

    line_endpoints: FloatArray = field(default_factory=lambda: _empty_f(0, 2, 2))
    line_angles: FloatArray = field(default_factory=lambda: _empty_f(0))
    line_lengths: FloatArray = field(default_factory=lambda: _empty_f(0))
    line_rms: FloatArray = field(default_factory=lambda: _empty_f(0))
    line_counts: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    line_weights: FloatArray = field(default_factory=lambda: _empty_f(0))
    corner_points: FloatArray = field(default_factory=lambda: _empty_f(0, 2))
    corner_lines: IntArray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.intp))
    corner_angles: FloatArray = field(default_factory=lambda: _empty_f(0))
    corner_weights: FloatArray = field(default_factory=lambda: _empty_f(0))
    points: FloatArray = field(default_factory=lambda: _empty_f(0, 2))
    normals: FloatArray = field(default_factory=lambda: _empty_f(0, 2))
    bearings: FloatArray = field(default_factory=lambda: _empty_f(0))
    point_sigma: FloatArray = field(default_factory=lambda: _empty_f(0))
    origin: SE2 | None = None

    @property
    def line_count(self) -> int:
        return int(self.line_lengths.size)

    @property
    def corner_count(self) -> int:
        return int(self.corner_weights.size)

    @property
    def total_weight(self) -> float:
        return float(self.line_weights.sum() + self.corner_weights.sum())

    def line(self, i: int) -> LineFeature:
        return LineFeature(
            endpoints=self.line_endpoints[i].copy(),
            angle=float(self.line_angles[i]),
            length_m=float(self.line_lengths[i]),
            rms_m=float(self.line_rms[i]),
            points=int(self.line_counts[i]),
            weight=float(self.line_weights[i]),
        )

    def corner(self, i: int) -> CornerFeature:
        a, b = self.corner_lines[i]
        return CornerFeature(
            point=self.corner_points[i].copy(), lines=(int(a), int(b)),
            angle=float(self.corner_angles[i]), weight=float(self.corner_weights[i]),
        )

    def lines(self) -> list[LineFeature]:
        return [self.line(i) for i in range(self.line_count)]

    def corners(self) -> list[CornerFeature]:
        return [self.corner(i) for i in range(self.corner_count)]

    def transformed(self, T: SE2) -> FeatureSet:
        """The same features seen from the frame ``T`` maps into (``T_new_old``)."""
        c, s = math.cos(T.theta), math.sin(T.theta)
        R = np.array([[c, s], [-s, c]])  # row-vector form of the rotation
        ends = self.line_endpoints @ R + np.array([T.x, T.y])
        corners = self.corner_points @ R + np.array([T.x, T.y])
        angles = (self.line_angles + T.theta + math.pi) % (2.0 * math.pi) - math.pi
        return FeatureSet(
            ends, angles, self.line_lengths, self.line_rms, self.line_counts, self.line_weights,
            corners, self.corner_lines, self.corner_angles, self.corner_weights,
            self.points @ R + np.array([T.x, T.y]), self.normals @ R, self.bearings, self.point_sigma,
            None if self.origin is None else T @ self.origin,
        )

    def filtered(self, min_weight: float) -> FeatureSet:
        """Only the features weighing at least ``min_weight``; corner line indices are remapped."""
        keep = self.line_weights >= min_weight
        keep_c = self.corner_weights >= min_weight
        if keep.all() and keep_c.all():
            return self
        remap = np.full(self.line_count + 1, -1, dtype=np.intp)
        remap[:-1][keep] = np.arange(int(keep.sum()))
        cl = self.corner_lines[keep_c]
        return FeatureSet(
            self.line_endpoints[keep], self.line_angles[keep], self.line_lengths[keep], self.line_rms[keep],
            self.line_counts[keep], self.line_weights[keep], self.corner_points[keep_c],
            remap[cl], self.corner_angles[keep_c], self.corner_weights[keep_c],
            self.points, self.normals, self.bearings, self.point_sigma, self.origin,
        )

    @staticmethod
    def concat(sets: Sequence[FeatureSet]) -> FeatureSet:
        """One set holding every feature of ``sets`` (all in one frame), e.g. a local map of keyframes.

        The union has no single sensor origin: its points are refined against by nearest neighbours.
        """
        if not sets:
            return FeatureSet()
        offsets = np.cumsum([0] + [fs.line_count for fs in sets[:-1]])
        corner_lines = [
            np.where(fs.corner_lines >= 0, fs.corner_lines + off, -1) for fs, off in zip(sets, offsets, strict=True)
        ]
        return FeatureSet(
            np.concatenate([fs.line_endpoints for fs in sets]),
            np.concatenate([fs.line_angles for fs in sets]),
            np.concatenate([fs.line_lengths for fs in sets]),
            np.concatenate([fs.line_rms for fs in sets]),
            np.concatenate([fs.line_counts for fs in sets]),
            np.concatenate([fs.line_weights for fs in sets]),
            np.concatenate([fs.corner_points for fs in sets]),
            np.concatenate(corner_lines).astype(np.intp).reshape(-1, 2),
            np.concatenate([fs.corner_angles for fs in sets]),
            np.concatenate([fs.corner_weights for fs in sets]),
            np.concatenate([fs.points for fs in sets]),
            np.concatenate([fs.normals for fs in sets]),
            np.concatenate([fs.bearings for fs in sets]),
            np.concatenate([fs.point_sigma for fs in sets]),
            sets[0].origin if len(sets) == 1 else None,
        )


#: the defaults, built once
_DEFAULT = FeatureConfig()


def scan_points(
    scan: LaserScan | NDArray[np.float64], *, minimum: int
) -> tuple[FloatArray, FloatArray | None, float | None]:
    """(M, 2) valid points in beam order, their bearings and the beam step (None for raw points)."""
    if isinstance(scan, LaserScan):
        ok = scan.valid_mask()
        count = int(ok.sum())
        if count < minimum:
            raise ScanError(
                f"scan has {count} valid returns of {scan.beam_count} beams; a line needs at least {minimum}"
            )
        r, a = scan.ranges[ok], scan.angles[ok]
        pts = np.empty((count, 2))
        np.multiply(r, np.cos(a), out=pts[:, 0])
        np.multiply(r, np.sin(a), out=pts[:, 1])
        step = abs(float(scan.angles[1] - scan.angles[0])) if scan.beam_count > 1 else None
        return pts, a, step
    pts = np.asarray(scan, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ScanError(f"extract_features needs a LaserScan or (N, 2) points, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ScanError("extract_features: points contain NaN or inf")
    if pts.shape[0] < minimum:
        raise ScanError(f"scan has {pts.shape[0]} points; a line needs at least {minimum}")
    return pts, None, None


def extract_features(scan: LaserScan | NDArray[np.float64], config: FeatureConfig | None = None) -> FeatureSet:
    """Lines and corners of one scan, in the laser frame.

    scan: a :class:`LaserScan`, or (N, 2) points in metres, ordered as the beams swept, sensor at the origin.
    Raises :class:`ScanError` for a scan with fewer valid points than a line needs, or NaN/inf points.
    Features lighter than ``config.min_weight`` are already dropped.
    """
    cfg = config or _DEFAULT
    minimum = max(cfg.min_line_points, cfg.segment.min_points)
    if isinstance(scan, LaserScan):
        return _extract_scan(scan, cfg, minimum)
    return extract_staged(*scan_points(scan, minimum=minimum), cfg)


def extract_staged(pts: FloatArray, bearings: FloatArray | None, step: float | None, cfg: FeatureConfig) -> FeatureSet:
    """:func:`extract_features` stage by stage (:func:`segment_points`, then the line and corner kernels) from
    :func:`scan_points`'s output; a scan's features come from one compiled call doing the same
    (:func:`_extract_scan`), this is its readable definition and the path of raw points."""
    seg = segment_points(pts, cfg.segment, bearings=bearings, step=step)
    lines = seg.lines
    assert lines is not None
    keep, ends, angles, length, w, normals = kernels.line_segments(
        seg.points, seg.sigma, seg.tangents, seg.starts, seg.ends, lines.centroid, lines.angle, lines.rms,
        cfg.min_line_points, cfg.min_line_length_m, cfg.max_line_rms_sigma, cfg.length_scale_m, cfg.count_scale,
        cfg.rms_scale_m, cfg.min_weight,
    )
    beam_step = step if step is not None else math.radians(0.5)
    corners = _corners(ends, angles, w, seg.clusters[keep], beam_step, cfg)
    # the points for the final refinement, sorted by bearing for the projective association
    order = np.argsort(seg.bearings, kind="stable")
    return FeatureSet(
        ends, angles, length, lines.rms[keep], lines.counts[keep], w, *corners,
        seg.points[order], normals[order], seg.bearings[order], seg.sigma[order], SE2.identity(),
    )


_PARAMS: dict[int, tuple[FeatureConfig, tuple[FloatArray, FloatArray, FloatArray]]] = {}


def _kernel_params(cfg: FeatureConfig) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The parameter vectors of :func:`_segment_kernels.extract_scan`, built once per config object."""
    hit = _PARAMS.get(id(cfg))
    if hit is not None and hit[0] is cfg:
        return hit[1]
    sc = cfg.segment
    sp = np.array([
        sc.noise_floor_m, sc.noise_rel_min, sc.noise_rel_max, math.radians(sc.breakpoint_lambda_deg),
        sc.max_gap_beams, sc.chord_min_m, sc.chord_noise_factor, sc.chord_max_points,
        math.radians(sc.corner_threshold_deg), sc.min_points, sc.split_rms_sigma, sc.split_sigma, sc.split_passes,
        math.radians(sc.merge_angle_deg), sc.merge_sigma,
    ], dtype=np.float64)  # fmt: skip
    lp = np.array([
        cfg.min_line_points, cfg.min_line_length_m, cfg.max_line_rms_sigma, cfg.length_scale_m, cfg.count_scale,
        cfg.rms_scale_m, cfg.min_weight,
    ], dtype=np.float64)  # fmt: skip
    cp = np.array([math.radians(cfg.corner_min_angle_deg), cfg.corner_max_gap_m, cfg.corner_gap_spacing])
    if len(_PARAMS) > 64:
        _PARAMS.clear()
    _PARAMS[id(cfg)] = (cfg, (sp, lp, cp))
    return sp, lp, cp


def _extract_scan(scan: LaserScan, cfg: FeatureConfig, minimum: int) -> FeatureSet:
    """:func:`extract_features` of a scan in one compiled call (:func:`_segment_kernels.extract_scan`: the
    same steps as :func:`scan_points`, :func:`segment_points`, the line and corner kernels and the sort)."""
    (count, ends, angles, lengths, rms, counts, weights, c_pts, c_lines, c_angles, c_weights, pts, normals, bearings,
     sigma) = kernels.extract_scan(
        scan.ranges, scan.angles, scan.range_min, scan.range_max, minimum, *_kernel_params(cfg)
    )  # fmt: skip
    if count < minimum:
        raise ScanError(f"scan has {count} valid returns of {scan.beam_count} beams; a line needs at least {minimum}")
    return FeatureSet(
        ends, angles, lengths, rms, counts, weights, c_pts, c_lines, c_angles, c_weights, pts, normals, bearings,
        sigma, SE2.identity(),
    )


def _corners(
    ends: FloatArray, angles: FloatArray, weights: FloatArray, clusters: IntArray, step: float,
    cfg: FeatureConfig,
) -> tuple[FloatArray, IntArray, FloatArray, FloatArray]:
    """Corners where consecutive lines of one cluster meet near their shared end (compiled loop).

    step: the angle between beams, radians; the gap allowed at a corner grows with the beam spacing there.
    """
    return kernels.line_corners(
        ends, angles, weights, clusters, step, math.radians(cfg.corner_min_angle_deg), cfg.corner_max_gap_m,
        cfg.corner_gap_spacing,
    )
