"""Point-to-point ICP with trimmed outliers: the classic baseline.

Besl & McKay, "A method for registration of 3-D shapes", IEEE PAMI 1992; trimming after
Chetverikov et al., "The Trimmed Iterative Closest Point algorithm", ICPR 2002.

Each iteration: associate every current point with its nearest reference point (a kd-tree
built once per reference), drop pairs beyond a distance gate, keep the best ``trim_fraction``
of the rest, and solve the rigid SE(2) update in closed form (Umeyama). The gate shrinks
each time the alignment settles at it, down to ``min_correspondence_m``; the match has
converged when the update is below tolerance at the smallest gate. Pairs are ranked for
trimming by their distance over the reference's local point spacing, so that far, sparsely
sampled walls (which carry most of the rotation) are not trimmed merely for being sparse.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from lidarslam.geometry import SE2, umeyama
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
class IcpConfig:
    """Point-to-point ICP settings (metres, radians)."""

    max_iterations: int = 60
    #: correspondence gate at the first iteration, metres; it shrinks by ``gate_decay`` per iteration
    max_correspondence_m: float = 1.0
    #: the gate never shrinks below this, metres (far, sparse points still need room)
    min_correspondence_m: float = 0.15
    gate_decay: float = 0.75
    #: fraction of the gated pairs kept, best first (trimmed ICP)
    trim_fraction: float = 0.95
    #: rank pairs for trimming by distance over the reference's local point spacing (so that
    #: sparse far returns are not trimmed for being sparse); False ranks by plain distance
    trim_by_spacing: bool = True
    #: the spacing never counts as smaller than this, metres (about the range noise)
    min_spacing_m: float = 0.01
    tolerance_m: float = 1e-4
    tolerance_rad: float = 1e-5
    #: the gate shrinks once an update is below these (a looser tolerance than the final one)
    stage_tolerance_m: float = 2e-3
    stage_tolerance_rad: float = 2e-4
    min_matches: int = 8
    #: a current point nearer than this to the reference after alignment counts as an inlier (score)
    inlier_distance_m: float = 0.05
    #: neighbours for the reference normals used only by the degeneracy test
    normal_neighbours: int = 15
    #: degenerate when fewer than this fraction of the point-to-line rows see the weakest direction
    degenerate_fraction: float = 0.04
    #: variance added along the unconstrained direction of a degenerate match (m², or rad²)
    degenerate_variance: float = 1.0

    def __post_init__(self) -> None:
        check_iterative_config(self)


class IcpMatcher:
    """Point-to-point ICP against one reference point set; the kd-tree is built once.

    ref_pts: (N, 2) metres in the reference frame.
    """

    method = "icp"

    def __init__(self, ref_pts: ArrayLike, config: IcpConfig | None = None) -> None:
        self.config = config or IcpConfig()
        self.ref = check_points(ref_pts, "icp reference", self.config.min_matches)
        self.tree = cKDTree(self.ref)
        self._normals: NDArray[np.float64] | None = None
        # the reference's own sampling gap at each point: a far, sparsely sampled wall leaves
        # its nearest neighbours further away, which is no reason to trim it
        gaps, _ = self.tree.query(self.ref, k=2, workers=1)
        self.spacing = np.maximum(gaps[:, 1], self.config.min_spacing_m)

    def normals(self) -> NDArray[np.float64]:
        """(N, 2) local line normals of the reference, computed on first use."""
        if self._normals is None:
            self._normals, _ = pca_normals(self.ref, self.tree, self.config.normal_neighbours)
        return self._normals

    def match(self, cur_pts: ArrayLike, initial: SE2 | None = None) -> MatchResult:
        """Align ``cur_pts`` (M, 2, current frame) to the reference; returns ``T_ref_cur``."""
        cur = check_points(cur_pts, "icp current", self.config.min_matches)

        def update(T: SE2, gate: float) -> tuple[SE2, float, float] | None:
            keep, ref_idx, _ = self._associate(cur, T, gate)
            if keep.sum() < self.config.min_matches:
                return None
            R, t, _ = umeyama(cur[keep], self.ref[ref_idx[keep]])
            T_new = SE2(float(t[0]), float(t[1]), math.atan2(R[1, 0], R[0, 0]))
            step = T.between(T_new)
            return T_new, step.translation_norm, abs(step.theta)

        return self._result(cur, iterate_with_shrinking_gate(self.config, initial or SE2.identity(), update))

    def _associate(
        self, cur: NDArray[np.float64], T: SE2, gate: float
    ) -> tuple[NDArray[np.bool_], NDArray[np.intp], NDArray[np.float64]]:
        """Nearest reference point of each transformed current point, gated then trimmed."""
        dist, idx = self.tree.query(T.apply(cur), k=1, distance_upper_bound=gate, workers=1)
        within = np.isfinite(dist)
        keep = np.zeros(cur.shape[0], dtype=bool)
        idx = np.where(within, idx, 0)
        if within.any():
            normalised = dist[within] / self.spacing[idx[within]] if self.config.trim_by_spacing else dist[within]
            keep[within] = trim_best(normalised, self.config.trim_fraction, self.config.min_matches)
        return keep, idx, dist

    def _result(self, cur: NDArray[np.float64], run: GatedRun[SE2]) -> MatchResult:
        cfg = self.config
        T = run.state
        keep, ref_idx, dist = self._associate(cur, T, run.gate)
        k = int(keep.sum())
        nearest = np.where(np.isfinite(dist), dist, np.inf)
        score = float(np.mean(nearest < cfg.inlier_distance_m))
        if k < cfg.min_matches:
            return too_few_correspondences(T, run.iterations, self.method, score=score, matches=k)
        matched_cur = cur[keep]
        residuals = dist[keep]
        rotated = rotate(matched_cur, T.theta)
        # point-to-point Hessian: rows [1, 0, -(Rp)_y] and [0, 1, (Rp)_x] per pair
        H = np.zeros((3, 3))
        H[0, 0] = H[1, 1] = k
        H[0, 2] = H[2, 0] = -rotated[:, 1].sum()
        H[1, 2] = H[2, 1] = rotated[:, 0].sum()
        H[2, 2] = float((rotated**2).sum())
        sigma2 = float((residuals**2).sum() / max(2 * k - 3, 1))
        # point-to-point information is never singular (it would call a corridor well
        # constrained), so test with the reference's local line normals instead
        J = line_jacobian(self.normals()[ref_idx[keep]], rotated)
        final = FinalAssociation(H, sigma2, J, rotated, self.ref[ref_idx[keep]], matched_cur, residuals)
        return gated_result(cfg, self.method, T, run, final, score)


def icp_points(
    ref_pts: ArrayLike, cur_pts: ArrayLike, initial: SE2 | None = None, config: IcpConfig | None = None
) -> MatchResult:
    """Point-to-point ICP of ``cur_pts`` (M, 2) onto ``ref_pts`` (N, 2), metres.

    initial: the guess of ``T_ref_cur`` (identity when None). Returns a :class:`MatchResult`
    with ``method="icp"``; ``score`` is the fraction of current points within
    ``inlier_distance_m`` of the reference after alignment.
    """
    return IcpMatcher(ref_pts, config).match(cur_pts, initial)
