"""Point-to-line ICP (PL-ICP).

Censi, "An ICP variant using a point-to-line metric", ICRA 2008.

Each current point is matched to a reference line through its nearest reference point. Two
line models: ``"segment"`` is Censi's, the segment between the nearest point and whichever of
its scan-order neighbours lies nearer (points in beam order, not across a range jump);
``"fit"`` (the default) is the total-least-squares line through the nearest point's
``normal_neighbours`` neighbours, precomputed once. The fitted line is the stronger baseline
on noisy scanners (RPLIDAR, Hokuyo: ~1 % range noise makes two-point normals wobble) and also
serves point sets without scan order (a submap); ``"segment"`` falls back to it across jumps.

The error is the distance of the transformed current point to its line. Pairs beyond a gate
are dropped (the gate shrinks each time the alignment settles) and the best ``trim_fraction``
kept; the update is one Gauss-Newton step on (x, y, theta) per association (the residual is
linear in x, y and the rotation is relinearised each time), which converges quadratically,
like Censi's closed-form solution of the same objective.

Degeneracy is judged from the point-to-line Jacobian: when almost no residual constrains the
weakest direction of ``J^T J`` (a corridor along its axis), ``degenerate`` is set and the
covariance is inflated along that direction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from lidarslam.errors import ConfigError
from lidarslam.geometry import SE2
from lidarslam.scan2d._gated_icp import (
    FinalAssociation,
    GatedRun,
    gated_result,
    iterate_with_shrinking_gate,
    too_few_correspondences,
    trim_best,
)
from lidarslam.scan2d._pointops import check_iterative_config, check_points, line_jacobian, pca_normals, rotate
from lidarslam.scan2d.result import MatchResult


@dataclass(frozen=True)
class PlIcpConfig:
    """PL-ICP settings (metres, radians)."""

    max_iterations: int = 40
    #: correspondence gate (distance to the nearest reference point) at the start, metres
    max_correspondence_m: float = 1.0
    #: the gate shrinks by ``gate_decay`` once the alignment settles, down to this
    min_correspondence_m: float = 0.3
    gate_decay: float = 0.6
    #: fraction of the gated pairs kept, smallest point-to-line error first
    trim_fraction: float = 0.95
    tolerance_m: float = 1e-4
    tolerance_rad: float = 1e-5
    stage_tolerance_m: float = 1e-3
    stage_tolerance_rad: float = 1e-4
    min_matches: int = 8
    #: "fit": local total-least-squares line; "segment": Censi's two-point segment (needs scan order)
    line_model: str = "fit"
    #: two scan-order neighbours further apart than this are not one surface (a range jump), metres
    max_segment_m: float = 0.5
    #: neighbours of the local line fit ("fit", the fallback of "segment", and the degeneracy test)
    normal_neighbours: int = 11
    inlier_distance_m: float = 0.05
    #: degenerate when fewer than this fraction of the point-to-line rows see the weakest direction
    degenerate_fraction: float = 0.04
    #: variance added along the unconstrained direction of a degenerate match (m², or rad²)
    degenerate_variance: float = 1.0

    def __post_init__(self) -> None:
        check_iterative_config(self)
        if self.line_model not in ("fit", "segment"):
            raise ConfigError(f"PlIcpConfig.line_model must be 'fit' or 'segment', got {self.line_model!r}")


class PlIcpMatcher:
    """PL-ICP against one reference; the kd-tree and the reference lines are computed once.

    ref_pts: (N, 2) metres in the reference frame.
    ordered: True when ``ref_pts`` are in scan (beam) order, so consecutive points can form
    segments (used by ``line_model="segment"``).
    """

    method = "plicp"

    def __init__(self, ref_pts: ArrayLike, config: PlIcpConfig | None = None, *, ordered: bool = True) -> None:
        self.config = cfg = config or PlIcpConfig()
        self.ref = check_points(ref_pts, "plicp reference", max(cfg.min_matches, 3))
        self.tree = cKDTree(self.ref)
        self.use_segments = ordered and cfg.line_model == "segment"
        # fallback lines (and the only ones for unordered sets): PCA over the nearest neighbours
        self.pca_normals, _ = pca_normals(self.ref, self.tree, cfg.normal_neighbours)
        # segment j joins reference points j and j + 1; usable when they are one surface
        seg = np.diff(self.ref, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.segment_ok = self.use_segments & (seg_len > 1e-9) & (seg_len <= cfg.max_segment_m)
        safe = np.where(seg_len > 1e-9, seg_len, 1.0)
        self.segment_normals = np.column_stack((-seg[:, 1] / safe, seg[:, 0] / safe))

    def lines(self, nearest: NDArray[np.intp], moved: NDArray[np.float64]) -> NDArray[np.float64]:
        """(K, 2) unit normal of the reference line matched to each moved current point.

        nearest: (K,) index of the nearest reference point; moved: (K, 2) points in the
        reference frame. The line passes through ``ref[nearest]``.
        """
        normals = self.pca_normals[nearest].copy()
        if not self.use_segments:
            return normals
        n_seg = self.segment_ok.size
        best = np.full(nearest.size, np.inf)
        for side in (-1, 0):  # segment (j-1, j) then (j, j+1)
            s = nearest + side
            ok = (s >= 0) & (s < n_seg)
            s_safe = np.clip(s, 0, n_seg - 1)
            ok &= self.segment_ok[s_safe]
            a, b = self.ref[s_safe], self.ref[s_safe + 1]
            ab = b - a
            u = np.clip(np.einsum("ij,ij->i", moved - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0, 1)
            dist = np.hypot(*(moved - a - u[:, None] * ab).T)
            better = ok & (dist < best)
            best = np.where(better, dist, best)
            normals[better] = self.segment_normals[s_safe[better]]
        return normals

    def match(self, cur_pts: ArrayLike, initial: SE2 | None = None) -> MatchResult:
        """Align ``cur_pts`` (M, 2, current frame) to the reference; returns ``T_ref_cur``."""
        cur = check_points(cur_pts, "plicp current", self.config.min_matches)

        def update(x: NDArray[np.float64], gate: float) -> tuple[NDArray[np.float64], float, float] | None:
            assoc = self._associate(cur, x, gate)
            if assoc is None:
                return None
            J, e, _, _, _ = assoc
            H = J.T @ J
            # a whisker of damping keeps an unconstrained direction (a corridor) at the guess
            H_damped = H + np.eye(3) * (1e-9 * np.trace(H) + 1e-12)
            step = -np.linalg.solve(H_damped, J.T @ e)
            x = x + step
            x[2] = math.atan2(math.sin(x[2]), math.cos(x[2]))
            return x, math.hypot(step[0], step[1]), abs(step[2])

        x0 = (initial or SE2.identity()).as_vector()
        return self._result(cur, iterate_with_shrinking_gate(self.config, x0, update))

    def _associate(
        self, cur: NDArray[np.float64], x: NDArray[np.float64], gate: float
    ) -> (
        tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]] | None
    ):
        """Jacobian (K, 3), residuals (K,), current and reference indices (K,), normals (K, 2)."""
        rotated = rotate(cur, float(x[2]))
        moved = rotated + x[:2]
        dist, idx = self.tree.query(moved, k=1, distance_upper_bound=gate, workers=1)
        cur_idx = np.flatnonzero(np.isfinite(dist))
        if cur_idx.size < self.config.min_matches:
            return None
        ref_idx = idx[cur_idx]
        normals = self.lines(ref_idx, moved[cur_idx])
        e = np.einsum("ij,ij->i", normals, moved[cur_idx] - self.ref[ref_idx])
        keep = trim_best(np.abs(e), self.config.trim_fraction, self.config.min_matches)
        cur_idx, ref_idx, normals, e = cur_idx[keep], ref_idx[keep], normals[keep], e[keep]
        J = line_jacobian(normals, rotated[cur_idx])
        return J, e, cur_idx, ref_idx, normals

    def _result(self, cur: NDArray[np.float64], run: GatedRun[NDArray[np.float64]]) -> MatchResult:
        cfg = self.config
        x = run.state
        T = SE2.from_vector(x)
        moved = T.apply(cur)
        assoc = self._associate(cur, x, run.gate)
        if assoc is None:
            return too_few_correspondences(T, run.iterations, self.method, score=0.0, matches=0)
        J, e, cur_idx, _, normals = assoc
        score = float(np.count_nonzero(np.abs(e) < cfg.inlier_distance_m) / cur.shape[0])
        sigma2 = float((e**2).sum() / max(e.size - 3, 1))
        # the matched reference point is the foot of the perpendicular on the reference line
        foot = moved[cur_idx] - e[:, None] * normals
        final = FinalAssociation(J.T @ J, sigma2, J, moved[cur_idx] - x[:2], foot, cur[cur_idx], np.abs(e))
        return gated_result(cfg, self.method, T, run, final, score)


def plicp_points(
    ref_pts: ArrayLike,
    cur_pts: ArrayLike,
    initial: SE2 | None = None,
    config: PlIcpConfig | None = None,
    *,
    ordered: bool = True,
) -> MatchResult:
    """PL-ICP of ``cur_pts`` (M, 2) onto ``ref_pts`` (N, 2), metres.

    ordered: whether ``ref_pts`` are in scan order (needed by ``line_model="segment"``); False for
    a point set without order (a submap), which always uses local line fits.
    Returns a :class:`MatchResult` with ``method="plicp"``; ``score`` is the fraction of current
    points within ``inlier_distance_m`` of their reference line after alignment.
    """
    return PlIcpMatcher(ref_pts, config, ordered=ordered).match(cur_pts, initial)
