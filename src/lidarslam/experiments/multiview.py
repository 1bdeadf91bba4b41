"""Multi-view refinement of scans aligned to a first one: each scan re-aligned to all the others.

Pairwise alignment to one reference scan is limited by what the pair shares (in the trapezoid experiment
14-37 % of the returns) and by the reference's own noise, which enters every alignment. Here, after the
pairwise alignments, every scan k >= 1 is aligned again to the *other* scans merged at their current
estimates (scan 0 stays fixed, so the poses remain in its frame), for two Gauss-Seidel rounds by default
(scan k uses the estimates of scans 1..k-1 already updated in this round; deterministic), each time by the
same matcher as the pairwise step.

The matchers take :class:`LaserScan`\\ s, and a merged cloud is not one: :func:`virtual_scan` renders the
merged others as scan k's sensor would see them from its current pose, a z-buffer over scan k's own beams:

- each other scan's surface is its polyline: neighbouring returns joined where no breakpoint separates
  them (the adaptive breakpoint of Borges & Aldon), placed in scan k's frame; a segment whose side its
  own sensor saw faces away from scan k's viewpoint is dropped (a back face);
- each of scan k's beams is intersected with every segment its bearing crosses (so a surface the others
  saw more sparsely than scan k's beams still covers them: no holes where a point cloud would have had
  gaps between its returns); the nearest intersection marks the visible surface, intersections within
  ``depth_gate_sigmas`` of the range noise behind it are that surface, the rest (occluded) are dropped;
- the beam's range is the mean of the surface's intersections weighted by 1/sigma^2 of their own noise
  (``sigma_rel`` x their range from their own sensor), re-gated once around that mean, so several noisy
  views give one less noisy range; a beam whose surface fewer than ``min_views`` other scans saw stays
  empty (no return).

The virtual scan is expressed in scan k's current frame, so the matcher starts from the identity and its
answer ``T_virtual_k`` updates ``T_0_k <- T_0_k @ T_virtual_k``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import EvalError, LidarSlamError
from lidarslam.geometry import SE2
from lidarslam.scan2d.matcher import MatchFn, estimate_of
from lidarslam.types.scan import LaserScan


@dataclass(frozen=True)
class MultiViewConfig:
    """rounds: passes over scans 1..n-1; tol_m / tol_deg: stop early once no scan moved more
    than this in a round. sigma_rel / sigma_abs_m: the range noise of the returns (sigma = max(abs, rel x
    range)), the sensor's data sheet; depth_gate_sigmas: how far behind a beam's nearest return (in sigmas
    at its range) a return still belongs to the visible surface; min_views: a beam needs returns from at
    least this many other scans (1: any). backface_cull: drop surfaces that face away. jacobi:
    every scan of a round against the previous round's poses (default Gauss-Seidel: the latest ones).
    The defaults (2 Gauss-Seidel rounds, 2 views) were chosen on the trapezoid experiment over 20 seeds
    (features and csm): more rounds let the per-match errors accumulate (only scan 0 anchors the others),
    beams seen by a single other scan add that scan's noise and misplacements. breakpoint_deg: the
    adaptive breakpoint's angle (neighbouring returns farther apart than a wall at this angle to the beam
    would leave, plus 3 sigma, lie on different surfaces); max_beams_per_segment: a segment crossing more
    beams is seen edge-on and left out."""

    rounds: int = 2
    tol_m: float = 1e-4
    tol_deg: float = 0.005
    sigma_rel: float = 0.01
    sigma_abs_m: float = 0.005
    depth_gate_sigmas: float = 4.0
    min_views: int = 2
    backface_cull: bool = True
    jacobi: bool = False
    breakpoint_deg: float = 10.0
    max_beams_per_segment: int = 8

    def __post_init__(self) -> None:
        if self.rounds < 0 or self.min_views < 1 or self.depth_gate_sigmas <= 0.0:
            raise EvalError(f"multi-view refinement needs rounds >= 0, min_views >= 1, a positive gate; got {self}")
        if self.sigma_rel < 0.0 or self.sigma_abs_m <= 0.0:
            raise EvalError("multi-view refinement needs sigma_rel >= 0 and sigma_abs_m > 0")


@dataclass(frozen=True)
class MultiViewResult:
    """poses: T_0_k for every scan (scan 0 the identity), in scan 0's laser frame. rounds: Gauss-Seidel
    rounds run; shifts_m / shifts_deg: per round the largest change of any scan's pose; ms: every matcher
    call's time (virtual scan built included), milliseconds; failures: calls that raised (pose kept)."""

    poses: tuple[SE2, ...]
    rounds: int
    shifts_m: tuple[float, ...]
    shifts_deg: tuple[float, ...]
    ms: tuple[float, ...]
    failures: int


def _regular_layout(scan: LaserScan) -> tuple[float, float, bool]:
    """(first angle, step, full turn) of a scan whose beams are evenly spaced; EvalError otherwise."""
    a = scan.angles
    if a.size < 3:
        raise EvalError(f"a virtual scan needs a template of at least 3 beams, got {a.size}")
    step = float((a[-1] - a[0]) / (a.size - 1))
    if step <= 0.0 or not np.allclose(np.diff(a), step, rtol=1e-6, atol=1e-9):
        raise EvalError("a virtual scan needs a template scan with evenly spaced, increasing beam angles")
    return float(a[0]), step, abs(a.size * step - 2.0 * math.pi) < 0.5 * step


def _surface_segments(scan: LaserScan, breakpoint_deg: float, sigma_rel: float) -> NDArray[np.float64]:
    """The surface a scan saw as a polyline: (S, 5) rows (xa, ya, xb, yb, range) for every pair of
    neighbouring beams whose returns lie on one surface (adaptive breakpoint, Borges & Aldon 2004: a gap
    wider than a wall at ``breakpoint_deg`` to the beam would leave, plus 3 sigma, is a break), in the
    laser frame; range: the mean of the two returns' ranges (their noise)."""
    ok = scan.valid_mask()
    r, a = scan.ranges, scan.angles
    i = np.flatnonzero(ok[:-1] & ok[1:] & (np.diff(a) > 0.0))
    if scan.beam_count > 2 and ok[-1] and ok[0] and abs((a[0] + 2.0 * math.pi - a[-1]) - (a[1] - a[0])) < 1e-6:
        i = np.append(i, scan.beam_count - 1)  # a full turn: the last beam neighbours the first
    j = (i + 1) % scan.beam_count
    pa = np.column_stack((r[i] * np.cos(a[i]), r[i] * np.sin(a[i])))
    pb = np.column_stack((r[j] * np.cos(a[j]), r[j] * np.sin(a[j])))
    dphi = np.abs(np.angle(np.exp(1j * (a[j] - a[i]))))
    lam = math.radians(breakpoint_deg)
    rmin = np.minimum(r[i], r[j])
    limit = rmin * np.sin(dphi) / np.sin(np.maximum(lam - dphi, 1e-3)) + 3.0 * sigma_rel * rmin
    same = np.hypot(*(pb - pa).T) <= limit
    return np.column_stack((pa[same], pb[same], 0.5 * (r[i] + r[j])[same]))


def virtual_scan(
    others: Sequence[LaserScan],
    T_view_other: Sequence[SE2],
    template: LaserScan,
    config: MultiViewConfig | None = None,
) -> LaserScan:
    """The scans ``others`` (placed in the view's frame by ``T_view_other``) as a scan with ``template``'s
    beams (angles, range limits) would see them from the view's origin: a z-buffer over the surfaces they
    saw (see the module docstring). Beams that see nothing are no-returns (inf). In the view's frame."""
    cfg = config or MultiViewConfig()
    if len(others) != len(T_view_other):
        raise EvalError(f"virtual_scan: {len(others)} scans but {len(T_view_other)} poses")
    a0, step, full_turn = _regular_layout(template)
    n_beams = template.beam_count
    segs, views = [], []
    for j, (s, T) in enumerate(zip(others, T_view_other, strict=True)):
        seg = _surface_segments(s, cfg.breakpoint_deg, cfg.sigma_rel)
        if seg.shape[0] == 0:
            continue
        pa, pb = T.apply(seg[:, 0:2]), T.apply(seg[:, 2:4])
        if cfg.backface_cull:  # the side the other sensor saw must face the view's origin
            d = pb - pa
            normal = np.column_stack((-d[:, 1], d[:, 0]))
            to_own = np.array([T.x, T.y]) - pa
            to_view = -pa
            facing = np.sign(np.einsum("ij,ij->i", normal, to_own)) * np.einsum("ij,ij->i", normal, to_view) > 0.0
            pa, pb, seg = pa[facing], pb[facing], seg[facing]
        segs.append(np.column_stack((pa, pb, seg[:, 4])))
        views.append(np.full(pa.shape[0], j))
    ranges = np.full(n_beams, np.inf)
    if not segs:
        return LaserScan(ranges, template.angles.copy(), range_min=template.range_min, range_max=template.range_max)
    S, view = np.concatenate(segs), np.concatenate(views)
    # the beams each segment spans (bearings measured from the first beam, the short way round)
    phi_a = np.arctan2(S[:, 1], S[:, 0]) - a0
    span = np.angle(np.exp(1j * (np.arctan2(S[:, 3], S[:, 2]) - a0 - phi_a)))
    lo, hi = np.minimum(phi_a, phi_a + span), np.maximum(phi_a, phi_a + span)
    first, last = np.ceil(lo / step).astype(np.intp), np.floor(hi / step).astype(np.intp)
    count = np.clip(last - first + 1, 0, cfg.max_beams_per_segment)
    count[last - first + 1 > cfg.max_beams_per_segment] = 0  # seen edge-on: says nothing about the range
    seg_of = np.repeat(np.arange(S.shape[0]), count)
    beam = first[seg_of] + (np.arange(seg_of.size) - np.repeat(np.cumsum(count) - count, count))
    if full_turn:
        beam = np.mod(beam, n_beams)
    inside = (beam >= 0) & (beam < n_beams)
    seg_of, beam = seg_of[inside], beam[inside]
    u = np.column_stack((np.cos(a0 + beam * step), np.sin(a0 + beam * step)))
    pa, d = S[seg_of, 0:2], S[seg_of, 2:4] - S[seg_of, 0:2]
    denom = u[:, 0] * d[:, 1] - u[:, 1] * d[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = (pa[:, 0] * d[:, 1] - pa[:, 1] * d[:, 0]) / denom  # ray t*u meets pa + s*d
    good = np.isfinite(rho) & (rho > 0.0)
    seg_of, beam, rho = seg_of[good], beam[good], rho[good]
    sigma = np.maximum(cfg.sigma_abs_m, cfg.sigma_rel * S[seg_of, 4])
    w = 1.0 / sigma**2
    nearest = np.full(n_beams, np.inf)
    np.minimum.at(nearest, beam, rho)
    gate = cfg.depth_gate_sigmas * np.maximum(cfg.sigma_abs_m, cfg.sigma_rel * nearest)
    surface = rho <= nearest[beam] + gate[beam]

    def weighted_mean(mask: NDArray[np.bool_]) -> NDArray[np.float64]:
        sw = np.bincount(beam[mask], weights=w[mask], minlength=n_beams)
        sv = np.bincount(beam[mask], weights=(w * rho)[mask], minlength=n_beams)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(sw > 0.0, sv / sw, np.nan)

    mean = weighted_mean(surface)
    # re-gated around the surface's mean (the nearest of several noisy views sits in front of it)
    surface = np.abs(rho - mean[beam]) <= cfg.depth_gate_sigmas * sigma
    mean = weighted_mean(surface)
    ok = np.isfinite(mean) & (mean >= template.range_min) & (mean <= template.range_max)
    if cfg.min_views > 1:
        pairs = np.unique(np.column_stack((beam[surface], view[seg_of[surface]])), axis=0)
        ok &= np.bincount(pairs[:, 0], minlength=n_beams) >= cfg.min_views
    ranges[ok] = mean[ok]
    return LaserScan(ranges, template.angles.copy(), range_min=template.range_min, range_max=template.range_max)


def refine_to_others(
    scans: Sequence[LaserScan],
    T_0_k: Sequence[SE2],
    fn: MatchFn,
    config: MultiViewConfig | None = None,
) -> MultiViewResult:
    """Gauss-Seidel multi-view refinement (module docstring): scans (n,), T_0_k (n,) their first estimates
    in scan 0's laser frame (``T_0_k[0]`` must be the identity: scan 0 is fixed), ``fn`` the matcher."""
    cfg = config or MultiViewConfig()
    if len(scans) != len(T_0_k) or len(scans) < 2:
        raise EvalError(f"multi-view refinement needs >= 2 scans and one pose each; got {len(scans)}, {len(T_0_k)}")
    if T_0_k[0].translation_norm > 1e-12 or abs(T_0_k[0].theta) > 1e-12:
        raise EvalError("multi-view refinement keeps scan 0 fixed: T_0_k[0] must be the identity")
    poses = list(T_0_k)
    shifts_m: list[float] = []
    shifts_deg: list[float] = []
    ms: list[float] = []
    failures = 0
    for _ in range(cfg.rounds):
        moved_m, moved_deg = 0.0, 0.0
        start = list(poses)
        for k in range(1, len(scans)):
            t0 = time.perf_counter()
            others = [j for j in range(len(scans)) if j != k]
            src = start if cfg.jacobi else poses
            T_k_0 = src[k].inverse()
            view = virtual_scan([scans[j] for j in others], [T_k_0 @ src[j] for j in others], scans[k], cfg)
            try:
                T_v_k, _, _ = estimate_of(fn(view, scans[k], SE2.identity()))
            except LidarSlamError:
                failures += 1
                T_v_k = SE2.identity()
            ms.append((time.perf_counter() - t0) * 1000.0)
            poses[k] = src[k] @ T_v_k
            moved_m = max(moved_m, T_v_k.translation_norm)
            moved_deg = max(moved_deg, abs(math.degrees(T_v_k.theta)))
        shifts_m.append(moved_m)
        shifts_deg.append(moved_deg)
        if moved_m <= cfg.tol_m and moved_deg <= cfg.tol_deg:
            break
    return MultiViewResult(tuple(poses), len(shifts_m), tuple(shifts_m), tuple(shifts_deg), tuple(ms), failures)
