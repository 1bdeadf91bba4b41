"""The feature matcher's last stage: a polish against a smooth model of the reference scan.

The point stage (:mod:`lidarslam.scan2d.point_refine`) measures each return along one normal: a wall's
fitted line, or a chord of two neighbours where no line was fitted. On clutter, curved furniture and wall
ends those normals are noisy and say nothing along the surface. The polish adds the model correlative
matchers use (Olson 2009; Cartographer's real-time matcher on its bicubic grid): a Gaussian field around the
reference polyline (its returns joined in bearing order where they lie closer than ``max_segment_m``),
truncated at ``gate_sigmas``. Without a grid: the field's Gauss-Newton system is the point-to-foot residual
on the nearest polyline segment, found projectively a few beams around each return's bearing, so it costs
what the point stage does. The two costs are summed (the point-to-line one as the point stage weighs it,
the field's as a Gaussian of ``sigma_m``) and minimised from the point stage's pose.

On simulated offices (exact truth, straight walls) the answer stays within 0.4 mm of the point stage's;
on the real logs it moves the median error 0.1-0.2 cm closer to the references (docs/BENCHMARKS.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lidarslam.geometry import SE2
from lidarslam.scan2d import _match_kernels as kernels
from lidarslam.scan2d.features import FeatureSet
from lidarslam.scan2d.point_refine import RefineConfig, inlier_scorer

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PolishConfig:
    """Final polish parameters (metres)."""

    sigma_m: float = 0.03  # the field's Gaussian around the reference polyline
    gate_sigmas: float = 3.0  # returns farther than this many sigmas from the polyline are outliers
    field_weight: float = 1.0  # the field's cost relative to the point-to-line cost
    max_segment_m: float = 0.5  # neighbouring reference returns farther apart than this are not joined
    max_points: int = 800  # current returns used (an even stride; the point stage's max_points caps it too)
    iterations: int = 4  # a few steps from the point stage's pose: more chase sub-millimetre noise
    converge_trans_m: float = 3e-4
    converge_rot_deg: float = 0.01
    min_matched: int = 6
    # the feature stage's pose is polished too when the point stage moved farther than this from it, and
    # replaces the point stage's answer when ``recheck_gain`` times as many returns support it
    recheck_m: float = 0.08
    recheck_deg: float = 2.0
    recheck_gain: float = 1.15


@dataclass(frozen=True)
class PolishResult:
    T_ref_cur: SE2
    iterations: int
    matched: int  # returns within the field's gate at the last iteration


def polyline_normal_equations(
    points: FloatArray, ref_points: FloatArray, ref_bearings: FloatArray, T: SE2, window: int,
    max_segment_m: float, gate_m: float,
) -> tuple[FloatArray, FloatArray, int, float]:
    """Point-to-polyline normal equations, the field term of :func:`_match_kernels.polish_normal_equations`
    (its numpy definition, which the tests compare it with).

    points: (M, 2) current returns in their frame; ref_points (P, 2) in the reference sensor's frame with
    ascending ``ref_bearings`` (P,); T: the pose of the current frame there. Returns H (3, 3), g (3,),
    matched count, sum of squared distances (m^2).
    """
    c, s = math.cos(T.theta), math.sin(T.theta)
    local = points @ np.array([[c, s], [-s, c]])
    q = local + np.array([T.x, T.y])
    a, d = ref_points[:-1], np.diff(ref_points, axis=0)
    l2 = np.einsum("ij,ij->i", d, d)
    j0 = np.searchsorted(ref_bearings, np.arctan2(q[:, 1], q[:, 0]))
    best = np.full(q.shape[0], np.inf)
    foot = np.zeros_like(q)
    for off in range(-window, window):
        j = j0 + off
        valid = (j >= 0) & (j < a.shape[0])
        jj = np.clip(j, 0, max(a.shape[0] - 1, 0))
        t = np.clip(np.einsum("ij,ij->i", q - a[jj], d[jj]) / np.maximum(l2[jj], 1e-12), 0.0, 1.0)
        f = a[jj] + t[:, None] * d[jj]
        d2 = np.where(valid & (l2[jj] < max_segment_m**2), np.einsum("ij,ij->i", q - f, q - f), np.inf)
        better = d2 < best
        best[better], foot[better] = d2[better], f[better]
    ok = best < gate_m**2
    r, lo = (q - foot)[ok], local[ok]
    jx = np.column_stack((np.ones(lo.shape[0]), np.zeros(lo.shape[0]), -lo[:, 1]))
    jy = np.column_stack((np.zeros(lo.shape[0]), np.ones(lo.shape[0]), lo[:, 0]))
    H = jx.T @ jx + jy.T @ jy
    g = jx.T @ r[:, 0] + jy.T @ r[:, 1]
    return H, g, int(ok.sum()), float(best[ok].sum())


def polish_pose(
    ref: FeatureSet, cur: FeatureSet, T_ref_cur: SE2, radius: float, damping: float, refine: RefineConfig,
    config: PolishConfig | None = None,
) -> PolishResult | None:
    """Polish ``T_ref_cur`` (a single-scan reference: ``ref.origin`` set, returns in bearing order) on the
    point-to-line plus polyline-field cost; None when fewer than ``min_matched`` returns lie in the field.

    refine: the point stage's parameters (its stride, noise floor, kernel, normal gate, window and final
    gate weigh the point-to-line term as that stage does); radius: the scene radius, metres, and
    damping: the Levenberg damping of the step (see ``point_refine.damped_solve``).
    """
    cfg = config or PolishConfig()
    origin = ref.origin
    if origin is None or ref.points.shape[0] < 3 or cur.points.shape[0] < 3:
        return None
    stride = max(1, math.ceil(cur.points.shape[0] / min(refine.max_points, cfg.max_points)))
    O_inv = origin.inverse()
    rpts, rn = ref.points, ref.normals
    if origin != SE2.identity():
        c0, s0 = math.cos(O_inv.theta), math.sin(O_inv.theta)
        rpts, rn = O_inv.apply(ref.points), ref.normals @ np.array([[c0, s0], [-s0, c0]])
    T = O_inv @ T_ref_cur
    gate = cfg.gate_sigmas * cfg.sigma_m
    x, y, th, it, matched, ok = kernels.polish_projective(
        cur.points, cur.normals, cur.point_sigma, rpts, rn, ref.point_sigma, ref.bearings, refine.sigma_floor_m**2,
        stride, T.x, T.y, T.theta, refine.gate_end_m, 1.0 / (refine.kernel_sigma * refine.kernel_sigma),
        refine.min_normal_cos, refine.window, cfg.max_segment_m**2, gate * gate,
        cfg.field_weight / (2.0 * cfg.sigma_m**2), cfg.iterations, radius, damping, float(cfg.min_matched),
        cfg.converge_trans_m, math.radians(cfg.converge_rot_deg),
    )  # fmt: skip
    if not ok:
        return None
    return PolishResult(T_ref_cur=origin @ SE2(x, y, th), iterations=int(it), matched=int(matched))


def polish_best(
    ref: FeatureSet, cur: FeatureSet, starts: list[SE2], radius: float, damping: float, refine: RefineConfig,
    config: PolishConfig, support_gate_m: float,
) -> tuple[PolishResult | None, int]:
    """:func:`polish_pose` from each of ``starts``, the first preferred: a later result replaces the best so
    far only when ``config.recheck_gain`` times as many current returns support its pose (within
    ``support_gate_m`` of a reference return of agreeing normal, :func:`point_refine.inlier_scorer`; a
    support score cannot rank poses a centimetre apart). Returns it and the index of its start (None, -1 when
    no polish succeeded)."""
    results = [polish_pose(ref, cur, T, radius, damping, refine, config) for T in starts]
    found = [(k, r) for k, r in enumerate(results) if r is not None]
    if len(found) < 2:
        return (found[0][1], found[0][0]) if found else (None, -1)
    assert ref.origin is not None
    support = inlier_scorer(
        ref.points, ref.normals, ref.bearings, ref.point_sigma, ref.origin, cur.points, cur.normals,
        cur.point_sigma, support_gate_m, refine,
    )
    scores = [support(r.T_ref_cur) for _, r in found]
    best = 0
    for i in range(1, len(found)):
        if scores[i] > config.recheck_gain * scores[best]:
            best = i
    return found[best][1], found[best][0]
