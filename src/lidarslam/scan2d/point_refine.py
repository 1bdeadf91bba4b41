"""Final point-level refinement of a feature match: point-to-line on the raw returns.

The feature stage gives a pose within a few centimetres; a few Gauss-Newton steps of every current return
against the reference's local lines (its fitted wall where the return lies on one, else the local chord)
take in the clutter and short structures that make no reliable feature. When the reference is one scan the
association is projective (Diosi & Kleeman's polar matching: the reference return at the nearest bearing, a
``searchsorted`` on its sorted bearings, O(N)); a union of scans falls back to nearest neighbours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from lidarslam.geometry import SE2
from lidarslam.scan2d import _match_kernels as kernels

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RefineConfig:
    """Point refinement parameters (metres)."""

    iterations: int = 6
    max_points: int = 800  # current returns used (an even stride through the scan)
    gate_start_m: float = 0.5  # a return farther than this from its reference point is not matched ...
    gate_end_m: float = 0.3  # ... shrinking to this
    kernel_sigma: float = 1.5  # Cauchy kernel scale, in sigmas of the pair's range noise
    sigma_floor_m: float = 0.05  # added to every point's noise sigma: real scans are not white noise
    min_normal_cos: float = 0.5  # the two returns' surface normals must agree this well
    window: int = 3  # projective association: the closest of the returns this many beams around the bearing
    min_overlap: float = 0.15  # refine only when this fraction of the current returns finds a partner
    converge_trans_m: float = 1e-3
    converge_rot_deg: float = 0.03


@dataclass(frozen=True)
class RefineResult:
    """The refined pose and the last normal equations (for the degeneracy verdict)."""

    T_ref_cur: SE2
    H: FloatArray
    matched: int
    used: int
    iterations: int
    rmse_m: float
    variance_factor: float  # weighted squared residuals over degrees of freedom (1 when the sigmas are right)


def damped_solve(H: FloatArray, g: FloatArray, radius: float, damping: float) -> tuple[float, float, float]:
    """Solve (H + lambda D) delta = -g with D = diag(1, 1, radius^2), lambda = damping x scaled trace.

    Directions the data barely constrain do not move. A 3x3 system: Cramer's rule on Python floats is
    several times faster than a LAPACK call at this size.
    """
    (a, b, c), (_, e, f), (_, _, i) = H.tolist()
    g0, g1, g2 = g.tolist()
    r2 = radius * radius
    lam = damping * (a + e + i / r2) + 1e-300
    a, e, i = a + lam, e + lam, i + lam * r2
    A = e * i - f * f
    B = c * f - b * i
    C = b * f - c * e
    det = a * A + b * B + c * C
    if not math.isfinite(det) or abs(det) < 1e-300:
        return 0.0, 0.0, 0.0
    E = a * i - c * c
    F = b * c - a * f
    K = a * e - b * b
    return (
        -(A * g0 + B * g1 + C * g2) / det,
        -(B * g0 + E * g1 + F * g2) / det,
        -(C * g0 + F * g1 + K * g2) / det,
    )


def refine_points(
    ref_points: FloatArray,
    ref_normals: FloatArray,
    ref_bearings: FloatArray | None,
    ref_sigma: FloatArray,
    ref_origin: SE2 | None,
    cur_points: FloatArray,
    cur_normals: FloatArray,
    cur_sigma: FloatArray,
    T_ref_cur: SE2,
    radius: float,
    damping: float,
    config: RefineConfig | None = None,
) -> RefineResult | None:
    """Refine ``T_ref_cur`` by point-to-line Gauss-Newton; None when too few returns match (then the
    feature estimate stands).

    ref_points / ref_normals: (P, 2) in the reference frame (normals unit, zero where unknown);
    ref_bearings: (P,) ascending beam angles in the reference sensor's frame, whose pose in the reference
    frame is ``ref_origin`` (None: nearest-neighbour association); ref_sigma / cur_sigma: (P,) / (M,) range
    noise, metres; cur_points / cur_normals: (M, 2) in the current frame.

    Each pair weighs 1 / (sigma_ref^2 + sigma_cur^2) times a Cauchy kernel in those sigmas: far, noisy
    returns count less, as they should.
    """
    cfg = config or RefineConfig()
    if ref_points.shape[0] < 3 or cur_points.shape[0] < 3:
        return None
    pairs = _weighted_pairs(ref_sigma, cur_points, cur_normals, cur_sigma, cfg)
    if ref_origin is not None and ref_bearings is not None:
        return _refine_projective(ref_points, ref_normals, ref_bearings, ref_origin, pairs, T_ref_cur, radius, damping,
                                  cfg)
    return _refine_nearest(ref_points, ref_normals, pairs, T_ref_cur, radius, damping, cfg)


@dataclass(frozen=True)
class _WeightedPairs:
    """What both associations weigh the pairs with: the strided current returns (pc, nc (K, 2)), the squared
    noise sigmas of the current (sc2 (K,)) and reference (sr2 (P,)) returns, floored; the Cauchy kernel's
    1 / scale^2; the fewest matches that still refine."""

    pc: FloatArray
    nc: FloatArray
    sc2: FloatArray
    sr2: FloatArray
    inv_k2: float
    min_matched: float


def _weighted_pairs(ref_sigma: FloatArray, cur_points: FloatArray, cur_normals: FloatArray, cur_sigma: FloatArray,
                    cfg: RefineConfig) -> _WeightedPairs:
    stride = max(1, math.ceil(cur_points.shape[0] / cfg.max_points))
    pc = np.ascontiguousarray(cur_points[::stride])
    nc = np.ascontiguousarray(cur_normals[::stride])
    sc2 = np.ascontiguousarray(cur_sigma[::stride] ** 2 + cfg.sigma_floor_m**2)
    sr2 = np.ascontiguousarray(ref_sigma**2 + cfg.sigma_floor_m**2)
    inv_k2 = 1.0 / (cfg.kernel_sigma * cfg.kernel_sigma)
    return _WeightedPairs(pc, nc, sc2, sr2, inv_k2, max(6.0, cfg.min_overlap * pc.shape[0]))


def _refine_projective(ref_points: FloatArray, ref_normals: FloatArray, ref_bearings: FloatArray, ref_origin: SE2,
                       pairs: _WeightedPairs, T_ref_cur: SE2, radius: float, damping: float,
                       cfg: RefineConfig) -> RefineResult | None:
    """:func:`refine_points` against one scan: in the reference sensor's frame, where bearings index the
    returns, the loop compiled (:func:`_match_kernels.refine_projective`)."""
    p = pairs
    O_inv = ref_origin.inverse()
    rpts = O_inv.apply(ref_points)
    c0, s0 = math.cos(O_inv.theta), math.sin(O_inv.theta)
    rn = ref_normals @ np.array([[c0, s0], [-s0, c0]])
    T = O_inv @ T_ref_cur
    x, y, th, H, matched, sum_r2, sum_wr2, it, ok = kernels.refine_projective(
        p.pc, p.nc, p.sc2, rpts, rn, p.sr2, np.ascontiguousarray(ref_bearings), T.x, T.y, T.theta, cfg.gate_start_m,
        cfg.gate_end_m, cfg.iterations, p.inv_k2, cfg.min_normal_cos, cfg.window, radius, damping, p.min_matched,
        cfg.converge_trans_m, math.radians(cfg.converge_rot_deg),
    )
    if not ok:
        return None
    rmse = math.sqrt(sum_r2 / matched)
    vf = sum_wr2 / max(matched - 3, 1)
    T_out = ref_origin @ SE2(x, y, th)
    # the normal matrix back in the reference frame: rotate its translation block
    c0, s0 = math.cos(ref_origin.theta), math.sin(ref_origin.theta)
    Rb = np.array([[c0, -s0, 0.0], [s0, c0, 0.0], [0.0, 0.0, 1.0]])
    H = Rb @ H @ Rb.T
    return RefineResult(
        T_ref_cur=T_out, H=H, matched=matched, used=int(p.pc.shape[0]), iterations=it, rmse_m=rmse,
        variance_factor=vf,
    )


def _refine_nearest(ref_points: FloatArray, ref_normals: FloatArray, pairs: _WeightedPairs, T_ref_cur: SE2,
                    radius: float, damping: float, cfg: RefineConfig) -> RefineResult | None:
    """:func:`refine_points` against a union of scans: nearest-neighbour association, the gate shrinking
    geometrically from ``gate_start_m`` to ``gate_end_m``."""
    p = pairs
    tree = cKDTree(ref_points)
    x, y, th = T_ref_cur.x, T_ref_cur.y, T_ref_cur.theta
    decay = (cfg.gate_end_m / cfg.gate_start_m) ** (1.0 / max(cfg.iterations - 1, 1))
    conv_rot = math.radians(cfg.converge_rot_deg)
    H = np.zeros((3, 3))
    matched = 0
    rmse = float("nan")
    vf = 1.0
    it = 0
    for iteration in range(1, cfg.iterations + 1):
        it = iteration
        gate = max(cfg.gate_start_m * decay ** (it - 1), cfg.gate_end_m)
        given = tree.query(SE2(x, y, th).apply(p.pc), k=1, distance_upper_bound=gate)[1].astype(np.intp)
        H, g, matched, sum_r2, sum_wr2 = kernels.point_normal_equations(
            p.pc, p.nc, p.sc2, ref_points, ref_normals, p.sr2, np.zeros(0), given, x, y, th, gate, p.inv_k2,
            cfg.min_normal_cos, cfg.window,
        )
        if matched < p.min_matched:
            # little overlap (a far viewpoint): the points would follow whatever they happen to hit
            return None
        dx, dy, dth = damped_solve(H, g, radius, damping)
        x, y, th = x + dx, y + dy, th + dth
        rmse = math.sqrt(sum_r2 / matched)
        vf = sum_wr2 / max(matched - 3, 1)
        if math.hypot(dx, dy) < cfg.converge_trans_m and abs(dth) < conv_rot:
            break
    return RefineResult(
        T_ref_cur=SE2(x, y, th), H=H, matched=matched, used=int(p.pc.shape[0]), iterations=it, rmse_m=rmse,
        variance_factor=vf,
    )


def inlier_fraction(
    ref_points: FloatArray,
    ref_normals: FloatArray,
    ref_bearings: FloatArray,
    ref_sigma: FloatArray,
    ref_origin: SE2,
    cur_points: FloatArray,
    cur_normals: FloatArray,
    cur_sigma: FloatArray,
    T_ref_cur: SE2,
    gate_m: float,
    config: RefineConfig | None = None,
) -> float:
    """Fraction of the (strided) current returns that land within ``gate_m`` of a reference return of
    agreeing normal at ``T_ref_cur``: a reference-free score of a pose, for choosing between candidates.

    Same arrays as :func:`refine_points` with a single-scan reference (projective association).
    """
    return inlier_scorer(
        ref_points, ref_normals, ref_bearings, ref_sigma, ref_origin, cur_points, cur_normals, cur_sigma, gate_m,
        config,
    )(T_ref_cur)


def inlier_scorer(
    ref_points: FloatArray,
    ref_normals: FloatArray,
    ref_bearings: FloatArray,
    ref_sigma: FloatArray,
    ref_origin: SE2,
    cur_points: FloatArray,
    cur_normals: FloatArray,
    cur_sigma: FloatArray,
    gate_m: float,
    config: RefineConfig | None = None,
) -> InlierScorer:
    """:func:`inlier_fraction` as a function of the pose, the arrays prepared once (for scoring many poses)."""
    return InlierScorer(
        ref_points, ref_normals, ref_bearings, ref_sigma, ref_origin, cur_points, cur_normals, cur_sigma, gate_m,
        config or RefineConfig(),
    )


class InlierScorer:
    """:func:`inlier_fraction` of any pose (``scorer(T_ref_cur)``) or of a grid of them
    (:meth:`grid`), with the arrays prepared once. Built by :func:`inlier_scorer`."""

    def __init__(
        self, ref_points: FloatArray, ref_normals: FloatArray, ref_bearings: FloatArray, ref_sigma: FloatArray,
        ref_origin: SE2, cur_points: FloatArray, cur_normals: FloatArray, cur_sigma: FloatArray, gate_m: float,
        cfg: RefineConfig,
    ) -> None:
        self.empty = ref_points.shape[0] < 3 or cur_points.shape[0] < 3
        if self.empty:
            return
        stride = max(1, math.ceil(cur_points.shape[0] / cfg.max_points))
        self.pc = np.ascontiguousarray(cur_points[::stride])
        self.O_inv = O_inv = ref_origin.inverse()
        rpts, rn = ref_points, ref_normals
        if ref_origin != SE2.identity():
            # into the reference sensor's frame, where bearings index the returns
            c0, s0 = math.cos(O_inv.theta), math.sin(O_inv.theta)
            rpts, rn = O_inv.apply(ref_points), ref_normals @ np.array([[c0, s0], [-s0, c0]])
        floor2 = cfg.sigma_floor_m**2
        self.nc = np.ascontiguousarray(cur_normals[::stride])
        self.sc2 = np.ascontiguousarray(cur_sigma[::stride] ** 2 + floor2)
        self.rpts, self.rn = np.ascontiguousarray(rpts), np.ascontiguousarray(rn)
        self.sr2 = np.ascontiguousarray(ref_sigma**2 + floor2)
        self.bearings = np.ascontiguousarray(ref_bearings)
        self.no_index = np.zeros(0, dtype=np.intp)
        self.inv_k2 = 1.0 / (cfg.kernel_sigma * cfg.kernel_sigma)
        self.gate_m, self.min_cos, self.window = gate_m, cfg.min_normal_cos, cfg.window

    def __call__(self, T_ref_cur: SE2) -> float:
        if self.empty:
            return 0.0
        T = self.O_inv @ T_ref_cur
        matched = kernels.point_normal_equations(
            self.pc, self.nc, self.sc2, self.rpts, self.rn, self.sr2, self.bearings, self.no_index, T.x, T.y,
            T.theta, self.gate_m, self.inv_k2, self.min_cos, self.window,
        )[2]
        return float(matched / self.pc.shape[0])

    def grid(self, base: SE2, offsets: FloatArray) -> FloatArray:
        """(K,) the scores of the poses ``base @ SE2(*offsets[k])``, offsets (K, 3) (x m, y m, theta rad), in
        one compiled call (:func:`_match_kernels.grid_inlier_fractions`)."""
        if self.empty:
            return np.zeros(offsets.shape[0])
        Oi = self.O_inv
        return kernels.grid_inlier_fractions(
            self.pc, self.nc, self.sc2, self.rpts, self.rn, self.sr2, self.bearings, np.array([Oi.x, Oi.y, Oi.theta]),
            np.array([base.x, base.y, base.theta]), np.ascontiguousarray(offsets, dtype=np.float64), self.gate_m,
            self.inv_k2, self.min_cos, self.window,
        )
