"""Pose graph over all overlapping pairs: scans aligned to a first one, refined by every pair's match.

Pairwise alignment of n scans to scan 0 uses n-1 of the n(n-1)/2 pairs. Here every pair (i, j), i < j,
whose returns overlap at the current estimates is matched by the same matcher (from the estimates'
``inv(T_0_i) @ T_0_j``), and the poses T_0_k (k >= 1) are the SE(2) least squares over all those relative
poses (GTSAM, Levenberg-Marquardt), each weighted by the inverse of its matcher's covariance and
Huber-robustified against a wrong match; scan 0 is held fixed, so the result is still in its frame, and
a scan that no pair reaches keeps its first estimate.
A matcher that returns only a pose (no covariance) gets ``fallback_sigma_m`` / ``fallback_sigma_deg``.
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
from lidarslam.posegraph import Anchor, Graph, diagonal_sigmas, gaussian_from_covariance, huber, poses_2d
from lidarslam.scan2d.matcher import MatchFn
from lidarslam.scan2d.result import MatchResult
from lidarslam.types.scan import LaserScan


@dataclass(frozen=True)
class PoseGraphConfig:
    """min_overlap: a pair is matched when at least this fraction of scan j's returns lie within
    overlap_gate_m of scan i's at the current estimate; huber_k: the robust kernel's threshold in sigmas
    (None: plain least squares); covariance_floor_m / covariance_floor_deg: added to every covariance's
    diagonal (a matcher's covariance is optimistic where its residuals are correlated); fallback_sigma_m /
    fallback_sigma_deg: the sigmas of a match without covariance."""

    min_overlap: float = 0.1
    overlap_gate_m: float = 0.1
    huber_k: float | None = 1.345
    covariance_floor_m: float = 1e-3
    covariance_floor_deg: float = 0.01
    fallback_sigma_m: float = 0.01
    fallback_sigma_deg: float = 0.1

    def __post_init__(self) -> None:
        if not (0.0 <= self.min_overlap <= 1.0) or self.overlap_gate_m <= 0.0:
            raise EvalError(f"pose graph needs 0 <= min_overlap <= 1 and a positive overlap gate; got {self}")
        sigmas = (self.fallback_sigma_m, self.fallback_sigma_deg, self.covariance_floor_m, self.covariance_floor_deg)
        if (self.huber_k is not None and self.huber_k <= 0.0) or min(sigmas) <= 0.0:
            raise EvalError(f"pose graph needs positive sigmas and Huber threshold; got {self}")


@dataclass(frozen=True)
class PoseGraphResult:
    """poses: T_0_k for every scan (scan 0 as given), in scan 0's laser frame. pairs: the (i, j) whose
    matches entered the graph; skipped: pairs with too little overlap, degenerate or failed matches;
    ms: every matcher call's time, milliseconds; failures: calls that raised."""

    poses: tuple[SE2, ...]
    pairs: tuple[tuple[int, int], ...]
    skipped: int
    ms: tuple[float, ...]
    failures: int


def overlap_fraction(ref: LaserScan, cur: LaserScan, T_ref_cur: SE2, gate_m: float) -> float:
    """The fraction of ``cur``'s returns within ``gate_m`` metres of one of ``ref``'s once placed by
    ``T_ref_cur`` (0 when either scan has no return)."""
    from scipy.spatial import cKDTree

    p_ref, p_cur = ref.points(), cur.points()
    if p_ref.shape[0] == 0 or p_cur.shape[0] == 0:
        return 0.0
    dist, _ = cKDTree(p_ref).query(T_ref_cur.apply(p_cur), distance_upper_bound=gate_m)
    return float(np.mean(np.isfinite(dist)))


def _covariance(out: SE2 | MatchResult, cfg: PoseGraphConfig) -> NDArray[np.float64]:
    floor = np.diag([cfg.covariance_floor_m**2, cfg.covariance_floor_m**2, math.radians(cfg.covariance_floor_deg) ** 2])
    if isinstance(out, MatchResult) and out.covariance.shape == (3, 3) and np.all(np.isfinite(out.covariance)):
        c = 0.5 * (out.covariance + out.covariance.T)
        w, v = np.linalg.eigh(c)
        return np.asarray((v * np.maximum(w, 0.0)) @ v.T + floor, dtype=np.float64)
    return np.diag([cfg.fallback_sigma_m**2, cfg.fallback_sigma_m**2, math.radians(cfg.fallback_sigma_deg) ** 2])


def refine_by_pose_graph(
    scans: Sequence[LaserScan],
    T_0_k: Sequence[SE2],
    fn: MatchFn,
    config: PoseGraphConfig | None = None,
) -> PoseGraphResult:
    """The pose graph of the module docstring: scans (n,), T_0_k (n,) their first estimates in scan 0's
    laser frame (``T_0_k[0]`` the identity: scan 0 stays fixed), ``fn`` the matcher."""
    cfg = config or PoseGraphConfig()
    n = len(scans)
    if n != len(T_0_k) or n < 2:
        raise EvalError(f"pose graph needs >= 2 scans and one pose each; got {n}, {len(T_0_k)}")
    if T_0_k[0].translation_norm > 1e-12 or abs(T_0_k[0].theta) > 1e-12:
        raise EvalError("pose graph keeps scan 0 fixed: T_0_k[0] must be the identity")
    graph = Graph(T_0_k)
    # a weak prior (10 m, 60 deg) at every first estimate: a scan no pair reaches keeps it, the others
    # do not feel it
    weak = diagonal_sigmas(np.array([10.0, 10.0, math.radians(60.0)]))
    for k in range(n):
        graph.prior(k, weak)
    graph.hold(0, Anchor.EQUALITY)
    pairs: list[tuple[int, int]] = []
    ms: list[float] = []
    skipped = failures = 0
    for i in range(n):
        for j in range(i + 1, n):
            initial = T_0_k[i].inverse() @ T_0_k[j]
            if overlap_fraction(scans[i], scans[j], initial, cfg.overlap_gate_m) < cfg.min_overlap:
                skipped += 1
                continue
            t0 = time.perf_counter()
            try:
                out = fn(scans[i], scans[j], initial)
            except LidarSlamError:
                out = None
            ms.append((time.perf_counter() - t0) * 1000.0)
            if out is None or (isinstance(out, MatchResult) and out.degenerate):
                failures += out is None
                skipped += 1
                continue
            T = out.T_ref_cur if isinstance(out, MatchResult) else out
            gauss = gaussian_from_covariance(_covariance(out, cfg))
            graph.between(i, j, T, gauss if cfg.huber_k is None else huber(gauss, cfg.huber_k))
            pairs.append((i, j))
    try:
        solved = graph.solve()
    except RuntimeError as err:
        raise EvalError(f"pose graph over {n} scans and {len(pairs)} pairs cannot be solved: {err}") from err
    poses = [T_0_k[0], *poses_2d(solved, range(1, n))]
    return PoseGraphResult(tuple(poses), tuple(pairs), skipped, tuple(ms), failures)
