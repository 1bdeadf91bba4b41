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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import MatchError
from lidarslam.geometry import SE2
from lidarslam.scan2d.features import FeatureConfig, FeatureSet, extract_features
from lidarslam.scan2d.result import MatchResult
from lidarslam.scan2d.scan import LaserScan

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FeatureMatcherConfig:
    """Feature matcher parameters (metres, degrees). Gates go from ``*_start`` to ``*_end`` geometrically."""

    features: FeatureConfig = field(default_factory=FeatureConfig)
    max_iterations: int = 30
    coarse_iterations: int = 6  # iterations over which the gates shrink from start to end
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
    converge_trans_m: float = 1e-4
    converge_rot_deg: float = 0.005
    degeneracy_ratio: float = 1e-3  # smallest / largest eigenvalue of the scaled normal matrix
    min_weight: float = 0.1  # features lighter than this are not matched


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


def _prepare_ref(ref: FeatureSet) -> _Ref:
    e = ref.line_endpoints
    a = e[:, 0]
    d = e[:, 1] - e[:, 0]
    length = np.hypot(d[:, 0], d[:, 1])
    d = d / np.maximum(length, 1e-12)[:, None]
    n = np.stack((-d[:, 1], d[:, 0]), axis=1)
    return _Ref(
        a=a, proj=np.concatenate((d, n)).T, off_u=np.einsum("ij,ij->i", a, d), off_v=np.einsum("ij,ij->i", a, n),
        length=length, normal=n, weight=ref.line_weights,
    )


def _schedule(start: float, end: float, it: int, coarse: int) -> float:
    if it >= coarse:
        return end
    return start * (end / start) ** (it / max(coarse, 1))


def _associate_lines(
    ref: _Ref, q: FloatArray, cur_len: FloatArray, gate_d: float, gate_sin: float, angle_cost: float
) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray, FloatArray]:
    """Match transformed current segments q (Lc, 2, 2) to reference lines.

    Returns the current and reference indices of the matches and the (K, 2) signed endpoint distances to the
    reference lines (the residuals) plus the matched current endpoints (K, 2, 2) in the reference frame.
    """
    lc, lr = q.shape[0], ref.length.size
    uv = q.reshape(-1, 2) @ ref.proj  # (2Lc, 2Lr): along then normal coordinates
    u = uv[:, :lr].reshape(lc, 2, lr) - ref.off_u
    v = uv[:, lr:].reshape(lc, 2, lr) - ref.off_v
    u0, u1, v0, v1 = u[:, 0], u[:, 1], v[:, 0], v[:, 1]
    # same direction (lines are oriented by the sweep) and within the orientation gate
    along = u1 - u0
    sin_d = np.abs(v1 - v0) / cur_len[:, None]
    ok = (along > 0.0) & (sin_d < gate_sin)
    # shortest distance between near-parallel segments: longitudinal gap and lateral offset
    gap = np.maximum(np.maximum(np.minimum(u0, u1) - ref.length, -np.maximum(u0, u1)), 0.0)
    lateral = np.where(v0 * v1 <= 0.0, 0.0, np.minimum(np.abs(v0), np.abs(v1)))
    dist = np.hypot(gap, lateral)
    ok &= dist < gate_d
    cost = np.where(ok, dist + angle_cost * sin_d, np.inf)
    best = np.argmin(cost, axis=1)
    rows = np.arange(lc)
    matched = np.isfinite(cost[rows, best])
    ci, ri = rows[matched], best[matched]
    res = np.stack((v0[ci, ri], v1[ci, ri]), axis=1)
    return ci, ri, res, q[ci]


def _corner_pairs(
    ref_pts: FloatArray, ref_ang: FloatArray, cur_pts: FloatArray, cur_ang: FloatArray, gate: float,
    angle_gate: float,
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    diff = cur_pts[:, None, :] - ref_pts[None, :, :]
    d2 = diff[..., 0] ** 2 + diff[..., 1] ** 2
    d2 = np.where(np.abs(cur_ang[:, None] - ref_ang[None, :]) < angle_gate, d2, np.inf)
    best = np.argmin(d2, axis=1)
    rows = np.arange(cur_pts.shape[0])
    ok = d2[rows, best] < gate * gate
    return rows[ok], best[ok]


def match_features(
    ref: FeatureSet,
    cur: FeatureSet,
    initial: SE2 | None = None,
    config: FeatureMatcherConfig | None = None,
) -> MatchResult:
    """Align the current features to the reference ones; returns ``T_ref_cur``.

    ref, cur: features in their own frames (ref may be a union of several scans' features).
    initial: a guess of ``T_ref_cur`` (identity when omitted).
    Raises :class:`MatchError` when either set has no features at all.
    """
    cfg = config or FeatureMatcherConfig()
    T = initial or SE2.identity()
    if ref.line_count + ref.corner_count == 0 or cur.line_count + cur.corner_count == 0:
        raise MatchError(
            f"feature matching needs features in both scans: reference has {ref.line_count} lines and "
            f"{ref.corner_count} corners, current {cur.line_count} lines and {cur.corner_count} corners"
        )
    ref = ref.filtered(cfg.min_weight)
    cur = cur.filtered(cfg.min_weight)
    counts: dict[str, object] = {
        "ref_lines": ref.line_count, "ref_corners": ref.corner_count,
        "cur_lines": cur.line_count, "cur_corners": cur.corner_count,
    }
    if ref.line_count + ref.corner_count == 0 or cur.line_count + cur.corner_count == 0:
        return MatchResult(
            T_ref_cur=T, covariance=np.diag([1e6, 1e6, 1e6]), iterations=0, converged=False, method="features",
            degenerate=True, details={**counts, "reason": "no feature above min_weight in one of the scans"},
        )
    rp = _prepare_ref(ref)
    cur_e = cur.line_endpoints
    cur_len = np.maximum(cur.line_lengths, 1e-9)
    cur_w = cur.line_weights
    total_w = float(cur_w.sum() + cfg.corner_weight * cur.corner_weights.sum())
    # rotation is scaled by the scene's radius when judging what the features constrain
    radius = float(np.sqrt(np.mean(np.concatenate((cur_e.reshape(-1, 2), cur.corner_points)) ** 2) * 2.0))
    radius = max(radius, 0.5)
    x, y, th = T.x, T.y, T.theta
    converged = False
    it = 0
    state: _Step | None = None
    for it in range(1, cfg.max_iterations + 1):
        k = it - 1
        gates = (
            _schedule(cfg.gate_dist_start_m, cfg.gate_dist_end_m, k, cfg.coarse_iterations),
            math.sin(math.radians(_schedule(cfg.gate_angle_start_deg, cfg.gate_angle_end_deg, k,
                                            cfg.coarse_iterations))),
            _schedule(cfg.corner_gate_start_m, cfg.corner_gate_end_m, k, cfg.coarse_iterations),
            _schedule(cfg.kernel_start_m, cfg.kernel_end_m, k, cfg.coarse_iterations),
        )
        state = _step(rp, ref, cur, cur_e, cur_len, cur_w, (x, y, th), gates, radius, cfg)
        if state is None:
            break
        dx, dy, dth = state.delta
        x, y, th = x + dx, y + dy, th + dth
        if k >= cfg.coarse_iterations and math.hypot(dx, dy) < cfg.converge_trans_m and abs(dth) < math.radians(
            cfg.converge_rot_deg
        ):
            converged = True
            break
    T_final = SE2(x, y, th)
    if state is None:
        return MatchResult(
            T_ref_cur=T_final, covariance=np.diag([1e6, 1e6, 1e6]), iterations=it, converged=False,
            method="features", degenerate=True,
            details={**counts, "reason": "no feature of the current scan matched the reference"},
        )
    return _result(T_final, state, it, converged, total_w, radius, counts, cfg)


@dataclass(frozen=True)
class _Step:
    delta: tuple[float, float, float]
    H: FloatArray
    sq_res: float
    dof: int
    weak: FloatArray | None
    eig_ratio: float
    matched_ref: FloatArray
    matched_cur: FloatArray
    residuals: FloatArray
    matched_weight: float
    line_matches: int
    corner_matches: int


def _step(
    rp: _Ref, ref: FeatureSet, cur: FeatureSet, cur_e: FloatArray, cur_len: FloatArray, cur_w: FloatArray,
    pose: tuple[float, float, float], gates: tuple[float, float, float, float], radius: float,
    cfg: FeatureMatcherConfig,
) -> _Step | None:
    """One association and one Gauss-Newton step at ``pose``; None when nothing matches."""
    x, y, th = pose
    gate_d, gate_sin, gate_c, kernel = gates
    c, s = math.cos(th), math.sin(th)
    rot_t = np.array([[c, s], [-s, c]])
    t = np.array([x, y])
    q = cur_e @ rot_t + t  # (Lc, 2, 2) in the reference frame
    rows: list[FloatArray] = []
    res_list: list[FloatArray] = []
    w_list: list[FloatArray] = []
    mref: list[FloatArray] = []
    mcur: list[FloatArray] = []
    matched_weight = 0.0
    nl = nc = 0
    if rp.length.size and cur_e.shape[0]:
        ci, ri, res, qm = _associate_lines(rp, q, cur_len, gate_d, gate_sin, cfg.angle_cost_m)
        nl = ci.size
        if nl:
            n = np.repeat(rp.normal[ri], 2, axis=0)  # (2K, 2)
            qp = qm.reshape(-1, 2)
            lever = qp - t
            J = np.empty((2 * nl, 3))
            J[:, 0] = n[:, 0]
            J[:, 1] = n[:, 1]
            J[:, 2] = n[:, 1] * lever[:, 0] - n[:, 0] * lever[:, 1]
            r = res.reshape(-1)
            w = np.repeat(np.sqrt(cur_w[ci] * rp.weight[ri]), 2)
            rows.append(J)
            res_list.append(r)
            w_list.append(w)
            mref.append(qp - r[:, None] * n)
            mcur.append(cur_e[ci].reshape(-1, 2))
            matched_weight += float(cur_w[ci].sum())
    if ref.corner_count and cur.corner_count:
        qc = cur.corner_points @ rot_t + t
        cc, rc = _corner_pairs(
            ref.corner_points, ref.corner_angles, qc, cur.corner_angles, gate_c, math.radians(cfg.corner_angle_gate_deg)
        )
        nc = cc.size
        if nc:
            diff = qc[cc] - ref.corner_points[rc]
            lever = qc[cc] - t
            J = np.zeros((2 * nc, 3))
            J[0::2, 0] = 1.0
            J[1::2, 1] = 1.0
            J[0::2, 2] = -lever[:, 1]
            J[1::2, 2] = lever[:, 0]
            wc = cfg.corner_weight * np.sqrt(cur.corner_weights[cc] * ref.corner_weights[rc])
            rows.append(J)
            res_list.append(diff.reshape(-1))
            w_list.append(np.repeat(wc, 2))
            mref.append(ref.corner_points[rc])
            mcur.append(cur.corner_points[cc])
            matched_weight += float(cfg.corner_weight * cur.corner_weights[cc].sum())
    if not rows:
        return None
    J = np.concatenate(rows) if len(rows) > 1 else rows[0]
    r = np.concatenate(res_list) if len(res_list) > 1 else res_list[0]
    w = np.concatenate(w_list) if len(w_list) > 1 else w_list[0]
    w = w / (1.0 + (r / kernel) ** 2)  # Cauchy
    Jw = J * w[:, None]
    H = J.T @ Jw
    g = Jw.T @ r
    # eigen-analysis with rotation scaled by the radius: step only where the features constrain
    S = np.array([1.0, 1.0, 1.0 / radius])
    Hs = H * S[:, None] * S[None, :]
    evals, evecs = np.linalg.eigh(Hs)
    top = max(float(evals[-1]), 1e-12)
    strong = evals > cfg.degeneracy_ratio * top
    coeff = (evecs.T @ (g * S))[strong] / evals[strong]
    delta = -S * (evecs[:, strong] @ coeff)
    weak = None if strong.all() else evecs[:, ~strong]
    if not strong.all() and nc == 0 and nl == 0:
        return None
    ref_pts = np.concatenate(mref) if len(mref) > 1 else mref[0]
    cur_pts = np.concatenate(mcur) if len(mcur) > 1 else mcur[0]
    per_res = np.concatenate((np.abs(res_list[0]), np.hypot(*res_list[-1].reshape(-1, 2).T))) if (
        nl and nc) else (np.abs(r) if nl else np.hypot(*r.reshape(-1, 2).T))
    return _Step(
        delta=(float(delta[0]), float(delta[1]), float(delta[2])), H=H, sq_res=float(w @ (r * r)),
        dof=max(r.size - 3, 1), weak=weak, eig_ratio=float(evals[0]) / top, matched_ref=ref_pts,
        matched_cur=cur_pts, residuals=per_res, matched_weight=matched_weight, line_matches=nl,
        corner_matches=nc,
    )


def _result(
    T: SE2, st: _Step, iterations: int, converged: bool, total_w: float, radius: float, counts: dict[str, object],
    cfg: FeatureMatcherConfig,
) -> MatchResult:
    """Covariance from the weighted normal matrix and the residual variance; the degeneracy verdict."""
    sigma2 = st.sq_res / st.dof
    degenerate = st.weak is not None
    if degenerate:
        cov = np.linalg.pinv(st.H) * sigma2
        assert st.weak is not None
        weak = st.weak[:, 0] * np.array([1.0, 1.0, 1.0 / radius])
        weak = weak / np.linalg.norm(weak)
        # nothing is known along the weak direction: say so in the covariance too
        cov = cov + 1e6 * np.outer(weak, weak)
    else:
        cov = np.linalg.inv(st.H) * sigma2
    details: dict[str, object] = {
        **counts, "matched_lines": st.line_matches, "matched_corners": st.corner_matches,
        "eigen_ratio": st.eig_ratio, "scene_radius_m": radius,
    }
    if degenerate:
        details["weak_direction"] = [float(v) for v in weak]
        details["reason"] = "the matched features do not constrain every direction"
    return MatchResult(
        T_ref_cur=T, covariance=cov, iterations=iterations, converged=converged,
        method="features", degenerate=degenerate, score=min(st.matched_weight / max(total_w, 1e-12), 1.0),
        matched_ref=st.matched_ref, matched_cur=st.matched_cur, residuals=st.residuals, details=details,
    )


def match_scans_features(
    ref: LaserScan, cur: LaserScan, initial: SE2 | None = None, config: FeatureMatcherConfig | None = None
) -> MatchResult:
    """Extract features of both scans and match them; ``T_ref_cur`` between the laser frames."""
    cfg = config or FeatureMatcherConfig()
    return match_features(extract_features(ref, cfg.features), extract_features(cur, cfg.features), initial, cfg)
