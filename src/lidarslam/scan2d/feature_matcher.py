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

Last of all (after the check below) the pose is polished (:mod:`lidarslam.scan2d.polish`): point-to-line plus a Gaussian
field around the reference polyline, which holds clutter and wall ends the fitted normals describe poorly.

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
from lidarslam.scan2d.polish import PolishConfig, polish_best
from lidarslam.scan2d.result import MatchResult
from lidarslam.types.scan import LaserScan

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
    # the last stage (single-scan references, after the point stage): point-to-line plus a Gaussian field
    # around the reference polyline (:mod:`lidarslam.scan2d.polish`); None: none
    polish: PolishConfig | None = field(default_factory=PolishConfig)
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
    # a fallback answer farther than ``fallback_far_m`` from the first one must be supported by
    # ``fallback_far_gain`` times as many returns (in a low-overlap scene a far basin can gather a few more
    # inliers by chance)
    fallback_far_m: float = 0.25
    fallback_far_gain: float = 1.25
    # second opinion (single-scan references): when the feature stage moved the pose more than
    # ``second_opinion_m`` or ``second_opinion_deg`` from the initial guess, the point stage also runs from
    # the guess itself and the pose more returns support is kept (lines can slide along a corridor-like scene)
    second_opinion_m: float = 0.2
    second_opinion_deg: float = 6.0


#: the defaults, built once (a config is a few nested dataclasses: not free per match)
_DEFAULT = FeatureMatcherConfig()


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
    T_feat: SE2 | None = None  # the feature stage's pose (the point stage starts from it)

    @property
    def line_cur(self) -> NDArray[np.intp]:
        return np.flatnonzero(self.line_ref >= 0)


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
    cfg = config or _DEFAULT
    T = initial or SE2.identity()
    for role, fs in (("reference", ref), ("current", cur)):
        if fs.line_lengths.size + fs.corner_weights.size == 0 and fs.points.shape[0] == 0:
            raise MatchError(f"feature matching: the {role} set has no lines, corners or points")
    ref = ref.filtered(cfg.min_weight)
    cur = cur.filtered(cfg.min_weight)
    counts: dict[str, object] = {
        "ref_lines": ref.line_count, "ref_corners": ref.corner_count,
        "cur_lines": cur.line_count, "cur_corners": cur.corner_count,
    }
    radius = _scene_radius(cur)
    have_features = ref.line_count + ref.corner_count > 0 and cur.line_count + cur.corner_count > 0
    single_scan = ref.origin is not None and ref.bearings.size == ref.points.shape[0]
    solve = (_compiled_solver if single_scan else _python_solver)(ref, cur, radius, have_features, cfg, counts)

    T_est, assoc, it, converged, refined = solve(T)
    if single_scan and refined is not None and _moved_far(T, T_est, cfg.second_opinion_m, cfg.second_opinion_deg):
        T_est, refined = _second_opinion(ref, cur, T, refined, radius, cfg, counts)
    # a refinement most returns agreed with needs no second opinion
    doubtful = refined is None or refined.matched < cfg.confident_overlap * refined.used
    if doubtful and cfg.fallback_turns_deg and single_scan:
        T_est, assoc, it, converged, refined = _fallback(
            ref, cur, T, (T_est, assoc, it, converged, refined), solve, cfg, counts)
    if single_scan and refined is not None and cfg.polish is not None and cfg.refine is not None:
        # the point stage's answer, and the feature stage's when the point stage moved it far (its
        # outliers can drag it off a pose the returns agreed with): the better-supported polish is kept
        starts = [T_est]
        if assoc is not None and assoc.T_feat is not None and _moved_far(
                T_est, assoc.T_feat, cfg.polish.recheck_m, cfg.polish.recheck_deg):
            starts.append(assoc.T_feat)
        polished, k = polish_best(
            ref, cur, starts, radius, cfg.damping, cfg.refine, cfg.polish, cfg.fallback_gate_m)
        if polished is not None:
            T_est = polished.T_ref_cur
            counts["polish_iterations"] = polished.iterations
            if k > 0:
                counts["polished_from"] = "feature stage"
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
    return _result(T_est, assoc, refined, ref, cur, it, converged, radius, counts, cfg)


#: what one match from one start pose gives: pose, last feature association, iterations, converged, point stage
Solution = tuple[SE2, _Assoc | None, int, bool, RefineResult | None]


def _scene_radius(cur: FeatureSet) -> float:
    """RMS distance of the current features from the sensor (m, at least 0.5): rotation is scaled by it
    against translation. The points' when there are no features."""
    e, c = cur.line_endpoints.ravel(), cur.corner_points.ravel()
    n = e.size + c.size
    if n == 0:
        p = cur.points.ravel()
        return max(math.sqrt(float(p @ p) / p.size * 2.0), 0.5) if p.size else 1.0
    return max(math.sqrt(float(e @ e + c @ c) / n * 2.0), 0.5)


def _python_solver(
    ref: FeatureSet, cur: FeatureSet, radius: float, have_features: bool, cfg: FeatureMatcherConfig,
    counts: dict[str, object],
) -> Callable[[SE2], Solution]:
    """The match from one start pose, any reference (a union of scans too: nearest-neighbour point stage)."""
    rp = _prepare_ref(ref)

    def solve(T0: SE2) -> Solution:
        T_est, assoc, it, converged = (
            _feature_loop(rp, ref, cur, T0, radius, cfg) if have_features else (T0, None, 0, False))
        if assoc is not None:
            assoc = replace(assoc, T_feat=T_est)
        refined = None
        if cfg.refine is not None and ref.points.shape[0] and cur.points.shape[0]:
            refined = _refine_best(ref, cur, T_est, T0, radius, cfg, cfg.refine, counts)
            if refined is not None:
                T_est = refined.T_ref_cur
        return T_est, assoc, it, converged, refined

    return solve


_PARAMS: dict[int, tuple[FeatureMatcherConfig, FloatArray, FloatArray]] = {}


def _kernel_params(cfg: FeatureMatcherConfig) -> tuple[FloatArray, FloatArray]:
    """The parameter vectors of :func:`_match_kernels.solve_pose`, built once per config object."""
    hit = _PARAMS.get(id(cfg))
    if hit is not None and hit[0] is cfg:
        return hit[1], hit[2]
    r = cfg.refine or RefineConfig()
    fp = np.array([
        cfg.gate_dist_start_m, cfg.gate_dist_end_m, cfg.gate_angle_start_deg, cfg.gate_angle_end_deg,
        cfg.corner_gate_start_m, cfg.corner_gate_end_m, cfg.kernel_start_m, cfg.kernel_end_m,
        cfg.angle_cost_m, math.radians(cfg.corner_angle_gate_deg), cfg.corner_weight, cfg.max_iterations,
        cfg.gate_decay, cfg.gate_dist_start_m, cfg.degeneracy_ratio, cfg.converge_trans_m,
        math.radians(cfg.converge_rot_deg),
    ], dtype=np.float64)  # fmt: skip
    rp = np.array([
        r.max_points, r.sigma_floor_m**2, r.gate_start_m, r.gate_end_m, r.iterations,
        1.0 / (r.kernel_sigma * r.kernel_sigma), r.min_normal_cos, r.window, cfg.damping, r.min_overlap,
        r.converge_trans_m, math.radians(r.converge_rot_deg), cfg.confident_overlap,
    ], dtype=np.float64)  # fmt: skip
    if len(_PARAMS) > 64:
        _PARAMS.clear()
    _PARAMS[id(cfg)] = (cfg, fp, rp)
    return fp, rp


def _compiled_solver(
    ref: FeatureSet, cur: FeatureSet, radius: float, have_features: bool, cfg: FeatureMatcherConfig,
    counts: dict[str, object],
) -> Callable[[SE2], Solution]:
    """The match from one start pose with a single-scan reference, in one compiled call
    (:func:`_match_kernels.solve_pose`: :func:`_feature_loop` then :func:`_refine_best`, the same maths)."""
    T_ref_sensor = ref.origin
    assert T_ref_sensor is not None
    fp, rp = _kernel_params(cfg)
    if T_ref_sensor.x == 0.0 and T_ref_sensor.y == 0.0 and T_ref_sensor.theta == 0.0:
        rpts, rn = ref.points, ref.normals
    else:
        # the reference returns in their sensor's frame, where bearings index them
        O_inv = T_ref_sensor.inverse()
        c0, s0 = math.cos(O_inv.theta), math.sin(O_inv.theta)
        rpts, rn = O_inv.apply(ref.points), ref.normals @ np.array([[c0, s0], [-s0, c0]])
    origin = np.array([T_ref_sensor.x, T_ref_sensor.y, T_ref_sensor.theta])
    do_refine = cfg.refine is not None and ref.points.shape[0] > 0 and cur.points.shape[0] > 0

    def solve(T0: SE2) -> Solution:
        (x, y, th, it, conv, H, g, sq, nres, line_ref, line_res, corner_ref, found, r_ok, rx, ry, rth, rH, matched,
         used, r_it, sum_r2, sum_wr2, from_start) = kernels.solve_pose(
            cur.line_endpoints, cur.line_lengths, cur.line_weights, cur.corner_points, cur.corner_angles,
            cur.corner_weights, ref.line_endpoints, ref.line_weights, ref.corner_points, ref.corner_angles,
            ref.corner_weights, fp, cur.points, cur.normals, cur.point_sigma, rpts, rn, ref.point_sigma,
            ref.bearings, origin, rp, T0.x, T0.y, T0.theta, radius, have_features, do_refine,
        )  # fmt: skip
        assoc = _Assoc(line_ref, line_res, corner_ref, H, g, sq, nres, SE2(x, y, th)) if found else None
        refined = None
        if r_ok:
            refined = RefineResult(
                T_ref_cur=SE2(rx, ry, rth), H=rH, matched=matched, used=used, iterations=r_it,
                rmse_m=math.sqrt(sum_r2 / matched), variance_factor=sum_wr2 / max(matched - 3, 1),
            )
            if from_start:
                counts["refined_from"] = "initial guess"
            return refined.T_ref_cur, assoc, it, conv, refined
        return (SE2(x, y, th) if found else T0), assoc, it, conv, None

    return solve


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
        offsets = [(dx, dy, k * step) for dx in (-h, 0.0, h) for dy in (-h, 0.0, h) for k in range(-4, 5)]
        scores = coarse.grid(T_init, np.array(offsets))
        starts += [T_init @ SE2(*offsets[k]) for k in np.argsort(-scores)[: cfg.fallback_grid_starts]]
    first_s = best_s
    for k, T0 in enumerate(starts):
        cand = solve(T0)
        s = support(cand[0])
        far = _moved_far(first[0], cand[0], cfg.fallback_far_m, 180.0)
        if s > best_s and (not far or s >= cfg.fallback_far_gain * first_s):
            best, best_s = cand, s
            counts["fallback_start"] = k
    counts["support"] = best_s
    return best


def _moved_far(T_a: SE2, T_b: SE2, max_m: float, max_deg: float) -> bool:
    d = T_a.inverse() @ T_b
    return math.hypot(d.x, d.y) > max_m or abs(math.degrees(d.theta)) > max_deg


def _second_opinion(
    ref: FeatureSet, cur: FeatureSet, T_init: SE2, refined: RefineResult, radius: float,
    cfg: FeatureMatcherConfig, counts: dict[str, object],
) -> tuple[SE2, RefineResult]:
    """The point stage from the initial guess itself, against the feature answer ``refined`` that moved far
    from it: the pose more returns support (within ``fallback_gate_m``) is kept. A few lines of a
    corridor-like scene can slide the features 0.2-0.6 m along it where the returns, started at the guess,
    stay (csail 161->162, orebro 123->124)."""
    rcfg = cfg.refine or RefineConfig()
    other = refine_points(
        ref.points, ref.normals, ref.bearings, ref.point_sigma, ref.origin, cur.points, cur.normals,
        cur.point_sigma, T_init, radius, cfg.damping, rcfg,
    )
    if other is None or ref.origin is None:
        return refined.T_ref_cur, refined
    support = inlier_scorer(
        ref.points, ref.normals, ref.bearings, ref.point_sigma, ref.origin, cur.points, cur.normals,
        cur.point_sigma, cfg.fallback_gate_m, rcfg,
    )
    if support(other.T_ref_cur) > support(refined.T_ref_cur):
        counts["refined_from"] = "initial guess (second opinion)"
        return other.T_ref_cur, other
    return refined.T_ref_cur, refined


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


def _result(
    T: SE2, a: _Assoc, refined: RefineResult | None, ref: FeatureSet, cur: FeatureSet,
    iterations: int, converged: bool, radius: float, counts: dict[str, object], cfg: FeatureMatcherConfig,
) -> MatchResult:
    """Matched features, covariance (inverse normal matrix times residual variance), degeneracy verdict
    (one compiled call, :func:`_match_kernels.match_summary`).

    The verdict is the point refinement's when it ran (it saw every return), else the features'.
    """
    # covariance: inverse weighted normal matrix times the residual variance, of the stage that set the pose
    if refined is not None:
        H_used, sigma2 = refined.H, refined.variance_factor
    else:
        H_used, sigma2 = a.H, a.sq_res / max(a.n_res - 3, 1)
    mref, mcur, res, n_lines, n_corners, matched_w, total_w, cov, ratio, weak, degenerate = kernels.match_summary(
        T.x, T.y, T.theta, cur.line_endpoints, a.line_ref, ref.line_endpoints, cur.corner_points, a.corner_ref,
        ref.corner_points, cur.line_weights, cur.corner_weights, cfg.corner_weight, H_used, sigma2, radius,
        cfg.degeneracy_ratio,
    )  # fmt: skip
    details: dict[str, object] = {
        **counts, "matched_lines": n_lines, "matched_corners": n_corners, "scene_radius_m": radius,
        "feature_iterations": iterations,
    }
    if refined is not None:
        details.update(
            refine_iterations=refined.iterations, refine_matched=refined.matched, refine_used=refined.used,
            refine_rmse_m=refined.rmse_m,
        )
        iterations += refined.iterations
    details["eigen_ratio"] = ratio
    if degenerate:
        # nothing is known along the weak direction: the covariance says so too
        details["weak_direction"] = [float(v) for v in weak]
        details["reason"] = "the matched features do not constrain every direction"
    if total_w > 0.0:
        score = min(matched_w / total_w, 1.0)
    else:
        score = refined.matched / max(refined.used, 1) if refined is not None else 0.0
    return MatchResult(
        T_ref_cur=T, covariance=cov, iterations=iterations, converged=converged, method="features",
        degenerate=degenerate, score=score, matched_ref=mref, matched_cur=mcur, residuals=res, details=details,
    )


def match_scans_features(
    ref: LaserScan, cur: LaserScan, initial: SE2 | None = None, config: FeatureMatcherConfig | None = None
) -> MatchResult:
    """Extract features of both scans and match them; ``T_ref_cur`` between the laser frames."""
    cfg = config or _DEFAULT
    return match_features(extract_features(ref, cfg.features), extract_features(cur, cfg.features), initial, cfg)


def warm_up() -> None:
    """Load (or, on a fresh checkout, compile) the matcher's compiled kernels, so that the first timed
    match does not pay for it (~0.3 s from the on-disk cache, seconds to compile)."""
    angles = np.linspace(-math.pi / 2, math.pi / 2, 181)
    # a corner of two walls, 3 m ahead and 2 m to the sides
    ranges = np.minimum(3.0 / np.maximum(np.abs(np.cos(angles)), 1e-3), 2.0 / np.maximum(np.abs(np.sin(angles)), 1e-3))
    scan = LaserScan(ranges=ranges, angles=angles)
    match_scans_features(scan, scan, SE2(0.02, -0.01, 0.01))
    # the final consistency check's kernels too (forced)
    forced = FeatureMatcherConfig(fallback_below=1.01, confident_overlap=1.01)
    match_scans_features(scan, scan, SE2(0.02, -0.01, 0.01), forced)
