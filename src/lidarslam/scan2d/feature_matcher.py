"""Feature-based scan matching: lines and corners in ICP-style iterations.

After Ren, Liu & He (2021, J. Shaanxi Univ. Sci. Technol. 39(3)): every iteration transforms the current
scan's features by the estimate, associates them with the reference's, and solves a weighted least-squares
step. A line segment is associated with the reference segment at the shortest segment-to-segment distance
(so pieces of a wall of different lengths still match), gated by orientation and distance; its error is the
signed distance of *both* its endpoints to the reference's infinite line. Corners match point to point.
Weights are the features' reliabilities times a Cauchy kernel; the gates and the kernel shrink from coarse
to fine over the iterations, and the features are re-associated every iteration.

The normal matrix tells what the features constrain: its eigenvalues, with rotation scaled by the scene's
radius, flag a degenerate geometry (a corridor of parallel walls says nothing about motion along it). The
step is then taken only in the constrained directions, the rest stays at the initial guess, and the result
says ``degenerate=True`` with the weak direction in ``details``.

A final consistency check (single-scan references): when too few of the current returns lie near the
reference at the result (``details["support"]``), the whole match is rerun from the initial guess turned by
a few degrees either way and from the best poses of a coarse grid around it, and the pose most returns
support is kept. It catches gross failures of
low-overlap pairs (two lines locked onto the wrong walls), not centimetre-level ones.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import MatchError
from lidarslam.geometry import SE2
from lidarslam.scan2d import _match_kernels as kernels
from lidarslam.scan2d.features import FeatureConfig, FeatureSet, extract_features
from lidarslam.scan2d.point_refine import RefineConfig, RefineResult, inlier_scorer, refine_points
from lidarslam.scan2d.result import MatchResult
from lidarslam.scan2d.scan import LaserScan

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FeatureMatcherConfig:
    """Feature matcher parameters (metres, degrees).

    Gates and the kernel scale run from ``*_start`` to ``*_end`` as the iterations converge.
    """

    features: FeatureConfig = field(default_factory=FeatureConfig)
    max_iterations: int = 15
    gate_decay: float = 0.5  # the gates shrink at least by this factor every iteration
    gate_dist_start_m: float = 1.0
    gate_dist_end_m: float = 0.2
    gate_angle_start_deg: float = 15.0
    gate_angle_end_deg: float = 6.0
    corner_gate_start_m: float = 0.8
    corner_gate_end_m: float = 0.2
    corner_angle_gate_deg: float = 25.0  # corners of clearly different opening do not match
    kernel_start_m: float = 0.15  # Cauchy kernel scale
    kernel_end_m: float = 0.03
    corner_weight: float = 1.0  # a corner's two residuals weigh this much relative to a line endpoint's
    angle_cost_m: float = 0.5  # association cost: distance + this times |sin| of the orientation difference
    converge_trans_m: float = 3e-3  # the point refinement takes it from there
    converge_rot_deg: float = 0.1
    degeneracy_ratio: float = 1e-3  # smallest / largest eigenvalue of the scaled normal matrix
    damping: float = 1e-3  # Levenberg damping relative to the normal matrix's scaled trace
    min_weight: float = 0.1  # features lighter than this are not matched
    refine: RefineConfig | None = field(default_factory=RefineConfig)  # None: features only
    confident_overlap: float = 0.6  # below this fraction of returns agreeing, the initial guess is tried too
    # final check (single-scan references): when fewer than ``fallback_below`` of the current returns lie
    # within ``fallback_gate_m`` of the reference at the result, the whole match is rerun from the initial
    # guess turned by each of ``fallback_turns_deg`` and the pose most returns support is kept
    fallback_below: float = 0.35
    fallback_gate_m: float = 0.1
    fallback_turns_deg: tuple[float, ...] = (0.0, -4.0, 4.0)
    # ... and from the best ``fallback_grid_starts`` of a grid around the guess: x and y at -h, 0, +h
    # (h = ``fallback_grid_m``, 0: no grid), heading at -4..4 steps of ``fallback_grid_deg``, scored on
    # ``fallback_grid_points`` returns
    fallback_grid_m: float = 0.1
    fallback_grid_deg: float = 1.5
    fallback_grid_starts: int = 2
    fallback_grid_points: int = 120


@dataclass(frozen=True)
class _Ref:
    """Reference lines prepared once: endpoints, unit directions, along/normal offsets of end 0."""

    a: FloatArray  # (L, 2)
    proj: FloatArray  # (2, 2L): columns are the directions then the normals
    off_u: FloatArray  # (L,) a . d
    off_v: FloatArray  # (L,) a . n
    length: FloatArray
    normal: FloatArray  # (L, 2)
    weight: FloatArray
    d: FloatArray  # (L, 2) unit directions
    sqrt_w: FloatArray  # (L,)
    corner_sqrt_w: FloatArray  # (C,)
    corners: FloatArray  # (C, 2)
    corner_angles: FloatArray  # (C,)


def _prepare_ref(ref: FeatureSet) -> _Ref:
    e = ref.line_endpoints
    a = e[:, 0]
    d = e[:, 1] - e[:, 0]
    length = np.hypot(d[:, 0], d[:, 1])
    d = d / np.maximum(length, 1e-12)[:, None]
    n = np.stack((-d[:, 1], d[:, 0]), axis=1)
    return _Ref(
        a=a, proj=np.concatenate((d, n)).T, off_u=np.einsum("ij,ij->i", a, d), off_v=np.einsum("ij,ij->i", a, n),
        length=length, normal=n, weight=ref.line_weights, d=np.ascontiguousarray(d),
        sqrt_w=np.sqrt(ref.line_weights), corner_sqrt_w=np.sqrt(ref.corner_weights),
        corners=np.ascontiguousarray(ref.corner_points), corner_angles=np.ascontiguousarray(ref.corner_angles),
    )


def _associate_lines(
    ref: _Ref, q: FloatArray, inv_len: FloatArray, gate_d: float, gate_sin: float, angle_cost: float
) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]:
    """Match transformed current segments q (Lc, 2, 2) to reference lines.

    Returns the current and reference indices of the matches and their (K, 2) signed endpoint distances
    to the reference lines (the residuals).
    """
    lc, lr = q.shape[0], ref.length.size
    uv = q.reshape(-1, 2) @ ref.proj  # (2Lc, 2Lr): along then normal coordinates
    u = uv[:, :lr].reshape(lc, 2, lr) - ref.off_u
    v = uv[:, lr:].reshape(lc, 2, lr) - ref.off_v
    u0, u1, v0, v1 = u[:, 0], u[:, 1], v[:, 0], v[:, 1]
    sin_d = np.abs(v1 - v0) * inv_len[:, None]
    # shortest distance between near-parallel segments: longitudinal gap and lateral offset (0 if crossing)
    gap = np.maximum(np.maximum(u0 - ref.length, -u1), 0.0)
    lateral = np.where(v0 * v1 <= 0.0, 0.0, np.minimum(np.abs(v0), np.abs(v1)))
    dist = np.hypot(gap, lateral)
    # same direction (lines are oriented by the sweep), within the orientation and distance gates
    ok = (u1 > u0) & (sin_d < gate_sin) & (dist < gate_d)
    cost = np.where(ok, dist + angle_cost * sin_d, np.inf)
    best = np.argmin(cost, axis=1)
    rows = np.arange(lc)
    ci = rows[ok[rows, best]]
    ri = best[ci]
    return ci, ri, np.stack((v0[ci, ri], v1[ci, ri]), axis=1)


def _corner_pairs(
    ref_pts: FloatArray, ref_ang: FloatArray, cur_pts: FloatArray, cur_ang: FloatArray, gate: float,
    angle_gate: float,
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    dx = cur_pts[:, 0, None] - ref_pts[None, :, 0]
    dy = cur_pts[:, 1, None] - ref_pts[None, :, 1]
    d2 = np.where(np.abs(cur_ang[:, None] - ref_ang[None, :]) < angle_gate, dx * dx + dy * dy, np.inf)
    best = np.argmin(d2, axis=1)
    rows = np.arange(cur_pts.shape[0])
    ok = d2[rows, best] < gate * gate
    return rows[ok], best[ok]


@dataclass(frozen=True)
class _Assoc:
    """The associations of one iteration and the weighted normal equations they give."""

    line_ref: NDArray[np.intp]  # (Lc,) reference line of each current line, -1 when unmatched
    line_res: FloatArray  # (Lc, 2) metres, both endpoints' signed distances
    corner_ref: NDArray[np.intp]  # (Cc,) reference corner of each current corner, -1 when unmatched
    H: FloatArray
    g: FloatArray
    sq_res: float
    n_res: int

    @property
    def line_cur(self) -> NDArray[np.intp]:
        return np.flatnonzero(self.line_ref >= 0)

    @property
    def corner_cur(self) -> NDArray[np.intp]:
        return np.flatnonzero(self.corner_ref >= 0)


@dataclass(frozen=True)
class _Cur:
    """Current features prepared once for the compiled association."""

    ends: FloatArray
    inv_len: FloatArray
    sqrt_w: FloatArray
    corners: FloatArray
    corner_angles: FloatArray
    corner_sqrt_w: FloatArray


def _prepare_cur(cur: FeatureSet) -> _Cur:
    return _Cur(
        ends=np.ascontiguousarray(cur.line_endpoints), inv_len=1.0 / np.maximum(cur.line_lengths, 1e-9),
        sqrt_w=np.sqrt(cur.line_weights), corners=np.ascontiguousarray(cur.corner_points),
        corner_angles=np.ascontiguousarray(cur.corner_angles), corner_sqrt_w=np.sqrt(cur.corner_weights),
    )


def _associate_and_linearise(
    rp: _Ref, ref: FeatureSet, cp: _Cur, pose: tuple[float, float, float],
    gates: tuple[float, float, float, float], cfg: FeatureMatcherConfig,
) -> _Assoc | None:
    """Association at ``pose`` and the Gauss-Newton normal equations; None when nothing matches.

    The loops run compiled (:func:`_match_kernels.feature_normal_equations`); :func:`_associate_lines`
    is the same line association written with numpy, its reference.
    """
    gate_d, gate_sin, gate_c, kernel = gates
    H, g, sq, nres, line_ref, line_res, corner_ref = kernels.feature_normal_equations(
        cp.ends, cp.inv_len, cp.sqrt_w, rp.a, rp.d, rp.off_u, rp.off_v, rp.length, rp.sqrt_w,
        cp.corners, cp.corner_angles, cp.corner_sqrt_w, rp.corners, rp.corner_angles, rp.corner_sqrt_w,
        pose[0], pose[1], pose[2], gate_d, gate_sin, cfg.angle_cost_m, gate_c,
        math.radians(cfg.corner_angle_gate_deg), kernel, cfg.corner_weight,
    )
    if nres == 0:
        return None
    return _Assoc(line_ref, line_res, corner_ref, H, g, float(sq), int(nres))


def _truncated_step(H: FloatArray, g: FloatArray, scale: FloatArray, ratio: float) -> tuple[float, float, float]:
    """Gauss-Newton step in the directions the features constrain (rotation scaled by the scene radius).

    Directions whose eigenvalue is below ``ratio`` times the largest do not move: a corridor's features
    leave the pose along it at the initial guess instead of drifting on noise.
    """
    evals, evecs = np.linalg.eigh(H * scale[:, None] * scale[None, :])
    strong = evals > ratio * max(float(evals[-1]), 1e-300)
    proj = (evecs.T @ (g * scale))[strong] / evals[strong]
    d = -scale * (evecs[:, strong] @ proj)
    return float(d[0]), float(d[1]), float(d[2])


def match_features(
    ref: FeatureSet,
    cur: FeatureSet,
    initial: SE2 | None = None,
    config: FeatureMatcherConfig | None = None,
) -> MatchResult:
    """Align the current features to the reference ones; returns ``T_ref_cur``.

    ref, cur: features in their own frames (ref may be a union of several scans' features).
    initial: a guess of ``T_ref_cur`` (identity when omitted).
    Raises :class:`MatchError` when either set has neither features nor points. Without features in one
    of them (after dropping those below ``min_weight``) only the point refinement runs; without that too,
    the result is ``converged=False, degenerate=True`` with the reason in ``details``.
    """
    cfg = config or FeatureMatcherConfig()
    T = initial or SE2.identity()
    for role, fs in (("reference", ref), ("current", cur)):
        if fs.line_count + fs.corner_count == 0 and fs.points.shape[0] == 0:
            raise MatchError(f"feature matching: the {role} set has no lines, corners or points")
    ref = ref.filtered(cfg.min_weight)
    cur = cur.filtered(cfg.min_weight)
    counts: dict[str, object] = {
        "ref_lines": ref.line_count, "ref_corners": ref.corner_count,
        "cur_lines": cur.line_count, "cur_corners": cur.corner_count,
    }
    rp = _prepare_ref(ref)
    pts = np.concatenate((cur.line_endpoints.reshape(-1, 2), cur.corner_points))
    if pts.shape[0] == 0:
        pts = cur.points
    # rotation is scaled by the scene's radius against translation
    radius = max(float(np.sqrt(np.mean(pts**2) * 2.0)), 0.5) if pts.shape[0] else 1.0
    have_features = ref.line_count + ref.corner_count > 0 and cur.line_count + cur.corner_count > 0

    def solve(T0: SE2) -> tuple[SE2, _Assoc | None, int, bool, RefineResult | None]:
        T_est, assoc, it, converged = (
            _feature_loop(rp, ref, cur, T0, radius, cfg) if have_features else (T0, None, 0, False))
        refined = None
        if cfg.refine is not None and ref.points.shape[0] and cur.points.shape[0]:
            refined = _refine_best(ref, cur, T_est, T0, radius, cfg, cfg.refine, counts)
            if refined is not None:
                T_est = refined.T_ref_cur
        return T_est, assoc, it, converged, refined

    T_est, assoc, it, converged, refined = solve(T)
    # a refinement most returns agreed with needs no second opinion
    doubtful = refined is None or refined.matched < cfg.confident_overlap * refined.used
    if doubtful and cfg.fallback_turns_deg and ref.origin is not None and ref.bearings.size == ref.points.shape[0]:
        T_est, assoc, it, converged, refined = _fallback(
            ref, cur, T, (T_est, assoc, it, converged, refined), solve, cfg, counts)
    if assoc is None and refined is None:
        reason = "no feature of the current scan matched the reference" if have_features else (
            "no feature above min_weight in one of the scans")
        return _failed(T, it, counts, reason)
    if assoc is None:
        # no usable features: the points alone set the pose
        assert refined is not None and cfg.refine is not None
        counts["reason"] = "no usable features: point refinement only"
        converged = refined.iterations < cfg.refine.iterations
        assoc = _Assoc(
            np.full(cur.line_count, -1, dtype=np.intp), np.zeros((cur.line_count, 2)),
            np.full(cur.corner_count, -1, dtype=np.intp), np.zeros((3, 3)), np.zeros(3), 0.0, 0,
        )
    return _result(T_est, assoc, refined, rp, ref, cur, it, converged, radius, counts, cfg)


def _fallback(
    ref: FeatureSet, cur: FeatureSet, T_init: SE2,
    first: tuple[SE2, _Assoc | None, int, bool, RefineResult | None],
    solve: Callable[[SE2], tuple[SE2, _Assoc | None, int, bool, RefineResult | None]],
    cfg: FeatureMatcherConfig, counts: dict[str, object],
) -> tuple[SE2, _Assoc | None, int, bool, RefineResult | None]:
    """The final consistency check: keep ``first`` when enough returns support it, else the best-supported
    of the matches rerun from the initial guess turned by ``cfg.fallback_turns_deg`` and from the best poses
    of a coarse grid around it (a wrong basin from a several-degree guess, or two lines of a low-overlap
    pair locked onto the wrong walls)."""
    origin = ref.origin
    assert origin is not None
    rcfg = cfg.refine or RefineConfig()

    support = inlier_scorer(
        ref.points, ref.normals, ref.bearings, ref.point_sigma, origin, cur.points, cur.normals, cur.point_sigma,
        cfg.fallback_gate_m, rcfg,
    )
    best, best_s = first, support(first[0])
    counts["support"] = best_s
    if best_s >= cfg.fallback_below:
        return best
    starts = [T_init @ SE2(0.0, 0.0, math.radians(turn)) for turn in cfg.fallback_turns_deg]
    if cfg.fallback_grid_m > 0.0:
        # the best-supported poses of a coarse grid around the guess (scored on a sparser set of returns)
        # start a match too
        coarse = inlier_scorer(
            ref.points, ref.normals, ref.bearings, ref.point_sigma, origin, cur.points, cur.normals,
            cur.point_sigma, cfg.fallback_gate_m, replace(rcfg, max_points=cfg.fallback_grid_points),
        )
        h, step = cfg.fallback_grid_m, math.radians(cfg.fallback_grid_deg)
        grid = [T_init @ SE2(dx, dy, k * step) for dx in (-h, 0.0, h) for dy in (-h, 0.0, h) for k in range(-4, 5)]
        scores = np.array([coarse(T) for T in grid])
        starts += [grid[k] for k in np.argsort(-scores)[: cfg.fallback_grid_starts]]
    for k, T0 in enumerate(starts):
        cand = solve(T0)
        s = support(cand[0])
        if s > best_s:
            best, best_s = cand, s
            counts["fallback_start"] = k
    counts["support"] = best_s
    return best


def _refine_best(
    ref: FeatureSet, cur: FeatureSet, T_feat: SE2, T_init: SE2, radius: float, cfg: FeatureMatcherConfig,
    rcfg: RefineConfig, counts: dict[str, object],
) -> RefineResult | None:
    """Point refinement from the features' pose; when few returns agree there, also from the initial guess
    (features can lock onto the wrong wall among few), keeping the start whose result more returns support."""

    def run(T0: SE2) -> RefineResult | None:
        return refine_points(
            ref.points, ref.normals, ref.bearings, ref.point_sigma, ref.origin, cur.points, cur.normals,
            cur.point_sigma, T0, radius, cfg.damping, rcfg,
        )

    best = run(T_feat)
    if T_init != T_feat and (best is None or best.matched < cfg.confident_overlap * best.used):
        other = run(T_init)
        if other is not None and (best is None or other.matched > best.matched):
            counts["refined_from"] = "initial guess"
            best = other
    return best


def _feature_loop(
    rp: _Ref, ref: FeatureSet, cur: FeatureSet, T: SE2, radius: float, cfg: FeatureMatcherConfig
) -> tuple[SE2, _Assoc | None, int, bool]:
    """ICP-style iterations over the features: (estimate, last association, iterations, converged).

    Coarse to fine: the gates start wide and follow the size of the last step (how wrong the pose still is),
    shrinking at least by ``gate_decay`` an iteration. Every iteration is :func:`_associate_and_linearise`
    then :func:`_truncated_step`; the loop runs compiled (:func:`_match_kernels.feature_iterations`).
    """
    cp = _prepare_cur(cur)
    gates = np.array([
        cfg.gate_dist_start_m, cfg.gate_dist_end_m, cfg.gate_angle_start_deg, cfg.gate_angle_end_deg,
        cfg.corner_gate_start_m, cfg.corner_gate_end_m, cfg.kernel_start_m, cfg.kernel_end_m,
    ])  # fmt: skip
    x, y, th, it, converged, H, g, sq, nres, line_ref, line_res, corner_ref, found = kernels.feature_iterations(
        cp.ends, cp.inv_len, cp.sqrt_w, rp.a, rp.d, rp.off_u, rp.off_v, rp.length, rp.sqrt_w,
        cp.corners, cp.corner_angles, cp.corner_sqrt_w, rp.corners, rp.corner_angles, rp.corner_sqrt_w,
        T.x, T.y, T.theta, radius, gates, cfg.angle_cost_m, math.radians(cfg.corner_angle_gate_deg),
        cfg.corner_weight, cfg.max_iterations, cfg.gate_decay, cfg.gate_dist_start_m, cfg.degeneracy_ratio,
        cfg.converge_trans_m, math.radians(cfg.converge_rot_deg),
    )
    if not found:
        return T, None, 0, False
    return SE2(x, y, th), _Assoc(line_ref, line_res, corner_ref, H, g, float(sq), int(nres)), int(it), bool(converged)


def _failed(T: SE2, iterations: int, counts: dict[str, object], reason: str) -> MatchResult:
    return MatchResult(
        T_ref_cur=T, covariance=np.diag([1e6, 1e6, 1e6]), iterations=iterations, converged=False,
        method="features", degenerate=True, details={**counts, "reason": reason},
    )


def _eigen_ratio(H: FloatArray, S: FloatArray) -> tuple[float, FloatArray]:
    """Smallest over largest eigenvalue of the scaled normal matrix, and the weakest direction (scaled back)."""
    evals, evecs = np.linalg.eigh(H * S[:, None] * S[None, :])
    top = max(float(evals[-1]), 1e-300)
    weak = evecs[:, 0] * S
    return float(evals[0]) / top, weak / np.linalg.norm(weak)


def _result(
    T: SE2, a: _Assoc, refined: RefineResult | None, rp: _Ref, ref: FeatureSet, cur: FeatureSet,
    iterations: int, converged: bool, radius: float, counts: dict[str, object], cfg: FeatureMatcherConfig,
) -> MatchResult:
    """Matched features, covariance (inverse normal matrix times residual variance), degeneracy verdict.

    The verdict is the point refinement's when it ran (it saw every return), else the features'.
    """
    ci, cc = a.line_cur, a.corner_cur
    ri, rc = a.line_ref[ci], a.corner_ref[cc]
    S = np.array([1.0, 1.0, 1.0 / radius])
    details: dict[str, object] = {
        **counts, "matched_lines": int(ci.size), "matched_corners": int(cc.size), "scene_radius_m": radius,
        "feature_iterations": iterations,
    }
    # covariance: inverse weighted normal matrix times the residual variance, of the stage that set the pose
    if refined is not None:
        H_used, sigma2 = refined.H, refined.variance_factor
        details.update(
            refine_iterations=refined.iterations, refine_matched=refined.matched, refine_used=refined.used,
            refine_rmse_m=refined.rmse_m,
        )
        iterations += refined.iterations
    else:
        H_used, sigma2 = a.H, a.sq_res / max(a.n_res - 3, 1)
    ratio, weak = _eigen_ratio(H_used, S)
    details["eigen_ratio"] = ratio
    degenerate = ratio < cfg.degeneracy_ratio
    if degenerate:
        # nothing is known along the weak direction: the covariance says so too
        cov = np.asarray(np.linalg.pinv(H_used) * sigma2 + 1e6 * np.outer(weak, weak), dtype=np.float64)
        details["weak_direction"] = [float(v) for v in weak]
        details["reason"] = "the matched features do not constrain every direction"
    else:
        cov = np.asarray(np.linalg.inv(H_used) * sigma2, dtype=np.float64)
    # correspondences: current endpoints and their feet on the reference lines; corners to corners
    n = np.repeat(rp.normal[ri], 2, axis=0)
    q_lines = T.apply(cur.line_endpoints[ci].reshape(-1, 2))
    q_res = np.einsum("ij,ij->i", q_lines - np.repeat(rp.a[ri], 2, axis=0), n)
    foot = q_lines - q_res[:, None] * n
    q_corners = T.apply(cur.corner_points[cc])
    c_res = np.hypot(*(q_corners - ref.corner_points[rc]).T)
    matched_w = float(cur.line_weights[ci].sum() + cfg.corner_weight * cur.corner_weights[cc].sum())
    total_w = float(cur.line_weights.sum() + cfg.corner_weight * cur.corner_weights.sum())
    if total_w > 0.0:
        score = min(matched_w / total_w, 1.0)
    else:
        score = refined.matched / max(refined.used, 1) if refined is not None else 0.0
    return MatchResult(
        T_ref_cur=T, covariance=cov, iterations=iterations, converged=converged, method="features",
        degenerate=degenerate, score=score,
        matched_ref=np.concatenate((foot, ref.corner_points[rc])),
        matched_cur=np.concatenate((cur.line_endpoints[ci].reshape(-1, 2), cur.corner_points[cc])),
        residuals=np.concatenate((np.abs(q_res), c_res)), details=details,
    )


def match_scans_features(
    ref: LaserScan, cur: LaserScan, initial: SE2 | None = None, config: FeatureMatcherConfig | None = None
) -> MatchResult:
    """Extract features of both scans and match them; ``T_ref_cur`` between the laser frames."""
    cfg = config or FeatureMatcherConfig()
    return match_features(extract_features(ref, cfg.features), extract_features(cur, cfg.features), initial, cfg)


def warm_up() -> None:
    """Load (or, on a fresh checkout, compile) the matcher's compiled kernels, so that the first timed
    match does not pay for it (~0.3 s from the on-disk cache, seconds to compile)."""
    angles = np.linspace(-math.pi / 2, math.pi / 2, 181)
    # a corner of two walls, 3 m ahead and 2 m to the sides
    ranges = np.minimum(3.0 / np.maximum(np.abs(np.cos(angles)), 1e-3), 2.0 / np.maximum(np.abs(np.sin(angles)), 1e-3))
    scan = LaserScan(ranges=ranges, angles=angles)
    match_scans_features(scan, scan, SE2(0.02, -0.01, 0.01))
