"""Loop closure: candidates near the current estimate, verified by branch and bound, refined, tested.

Candidates are older keyframes (outside the local map) whose estimated position lies within a radius
that grows with the distance travelled since the last accepted closure (the drift it may hide).
Each is verified by a wide-window correlative search (:mod:`lidarslam.slam2d.branch_bound`) of a
query submap (the current keyframe and its predecessors) against the candidate's submap (its
neighbouring keyframes), then refined by point-to-line registration. A closure is rejected when
the search scores low, when a distant pose scores almost as well (ambiguity), when the refined fit
has few inliers or a high residual, or when the fit leaves a direction unconstrained (a corridor).
The pipeline applies the last test, consistency with the rest of the graph, after optimising.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lidarslam.geometry import SE2
from lidarslam.slam2d.branch_bound import LikelihoodGrid
from lidarslam.slam2d.config import LoopClosureConfig
from lidarslam.slam2d.localmap import PointMap, register_points

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class LoopCandidateResult:
    """The outcome of verifying one candidate: ``T_cand_cur`` and covariance when accepted, else a reason."""

    candidate: int
    current: int
    accepted: bool
    reason: str
    T_cand_cur: SE2 | None = None
    covariance: FloatArray | None = None
    score: float = 0.0
    inlier_fraction: float = 0.0


@dataclass
class LoopCloser:
    """Finds and verifies loop closures. Caches candidate submaps per graph version (dropped on pickling)."""

    config: LoopClosureConfig
    distance_since_closure_m: float = 0.0
    attempts: int = 0
    _cache: OrderedDict[tuple[int, int], tuple[PointMap, LikelihoodGrid]] = field(
        default_factory=OrderedDict, repr=False
    )

    def __getstate__(self) -> dict[str, object]:
        state = dict(self.__dict__)
        state["_cache"] = OrderedDict()
        return state

    def search_radius_m(self) -> float:
        cfg = self.config
        return min(cfg.base_radius_m + cfg.radius_per_m * self.distance_since_closure_m, cfg.max_radius_m)

    def window_rad(self) -> float:
        cfg = self.config
        return min(cfg.base_window_rad + cfg.window_rad_per_m * self.distance_since_closure_m, cfg.max_window_rad)

    def candidates(self, poses: list[SE2], current: int) -> list[int]:
        """Older keyframes within the search radius of keyframe ``current``, nearest first, spread apart."""
        cfg = self.config
        last = current - cfg.min_keyframe_gap
        if last <= 0:
            return []
        xy = np.array([[p.x, p.y] for p in poses[:last]])
        here = np.array([poses[current].x, poses[current].y])
        dist = np.hypot(*(xy - here).T)
        radius = self.search_radius_m()
        near = np.flatnonzero(dist <= radius)
        order = near[np.argsort(dist[near], kind="stable")]
        picked: list[int] = []
        for k in order:
            if all(abs(int(k) - p) > cfg.submap_half_width for p in picked):
                picked.append(int(k))
            if len(picked) >= cfg.max_candidates:
                break
        return picked

    def _submap(
        self, poses: list[SE2], clouds: list[tuple[FloatArray, FloatArray]], center: int, version: int
    ) -> tuple[PointMap, LikelihoodGrid]:
        key = (center, version)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        cfg = self.config
        lo, hi = max(0, center - cfg.submap_half_width), min(len(clouds), center + cfg.submap_half_width + 1)
        ref = poses[center]
        parts = [(ref.between(poses[k]), clouds[k][0], clouds[k][1]) for k in range(lo, hi)]
        submap = PointMap.merge(parts, 0.5 * cfg.query_voxel_m)
        grid = LikelihoodGrid(submap.points, cfg.resolution_m, cfg.likelihood_sigma_m)
        self._cache[key] = (submap, grid)
        while len(self._cache) > 24:
            self._cache.popitem(last=False)
        return submap, grid

    def verify(
        self,
        poses: list[SE2],
        clouds: list[tuple[FloatArray, FloatArray]],
        candidate: int,
        current: int,
        version: int,
    ) -> LoopCandidateResult:
        """Verify one candidate. ``clouds[k]`` = (points, normals) of keyframe k in its own frame."""
        cfg = self.config
        self.attempts += 1
        submap, grid = self._submap(poses, clouds, candidate, version)
        cur = poses[current]
        first = max(0, current - cfg.query_keyframes + 1)
        query_parts = [(cur.between(poses[k]), clouds[k][0], clouds[k][1]) for k in range(first, current + 1)]
        query = PointMap.merge(query_parts, cfg.query_voxel_m)
        if query.size < 20 or submap.size < 20:
            return LoopCandidateResult(candidate, current, False, "too few points")
        initial = poses[candidate].between(cur)
        found = grid.search(
            query.points,
            initial,
            self.search_radius_m(),
            self.window_rad(),
            min_score=cfg.min_score,
            angular_step_rad=cfg.angular_step_rad or None,
        )
        if found is None:
            return LoopCandidateResult(candidate, current, False, "search score below minimum")
        if found.rival_score > 0.97 * found.score:
            return LoopCandidateResult(candidate, current, False, "ambiguous: a distant pose scores as well",
                                       score=found.score)
        match = register_points(
            submap,
            query.points,
            found.T_map_query,
            max_correspondence_m=3.0 * cfg.resolution_m,
            min_correspondence_m=cfg.refine_correspondence_m,
            iterations=30,
        )
        inliers = match.score
        sigma = float(match.details.get("sigma_m", 1.0))  # type: ignore[arg-type]
        min_eigen = float(match.details.get("min_eigen", 0.0))  # type: ignore[arg-type]
        reason = ""
        shift = match.T_ref_cur.between(found.T_map_query)
        covariance = match.covariance
        degenerate = min_eigen < cfg.min_constraint_eigen
        if inliers < cfg.min_inlier_fraction:
            reason = "few inliers after refinement"
        elif sigma > cfg.max_rmse_m:
            reason = "residual too high after refinement"
        elif degenerate and cfg.corridor_sigma_m <= 0.0:
            reason = "degenerate: a direction is unconstrained"
        elif abs(shift.theta) > 0.05 or _across(shift, match.details, degenerate) > 4.0 * cfg.resolution_m:
            reason = "refinement left the search peak"
        if reason:
            return LoopCandidateResult(
                candidate, current, False, reason, score=found.score, inlier_fraction=inliers
            )
        if degenerate:
            # A corridor: the closure holds across it and in heading; along it, it says nothing.
            covariance = free_weak_direction(covariance, match.details, cfg.corridor_sigma_m)
        return LoopCandidateResult(
            candidate, current, True, "accepted (corridor)" if degenerate else "accepted",
            match.T_ref_cur, covariance, found.score, inliers,
        )


def _across(shift: SE2, details: dict[str, object], degenerate: bool) -> float:
    """How far ``shift`` moved, not counting its part along a corridor's free direction."""
    t = np.array([shift.x, shift.y])
    if degenerate:
        d = np.asarray(details.get("weak_direction", (1.0, 0.0)), dtype=np.float64)
        t = t - (t @ d) * d
    return float(np.hypot(t[0], t[1]))


def free_weak_direction(covariance: FloatArray, details: dict[str, object], sigma_m: float) -> FloatArray:
    """``covariance`` (3, 3) with ``sigma_m`` added along the registration's least constrained translation.

    ``details["weak_direction"]``: the unit (x, y) vector of the smallest eigenvalue of the translational
    Hessian, in the reference frame.
    """
    d = np.asarray(details.get("weak_direction", (1.0, 0.0)), dtype=np.float64)
    out = np.array(covariance, dtype=np.float64)
    out[:2, :2] += sigma_m**2 * np.outer(d, d)
    return out
