"""Loop closure: candidates near the current estimate, verified by branch and bound, refined, tested.

Candidates are older keyframes (outside the local map) whose estimated position lies within a radius
that grows with the distance travelled between them and the current keyframe, counted along the pose
graph (:func:`travel_between`): the drift the graph may hide between the two. An accepted closure that
holds the position is a shortcut there, so the robot that comes back to a place it closed a loop at
searches it narrowly, and one that comes back to the start of a long chain searches wide, however
recently it closed a loop elsewhere (slam_toolbox and Karto search within a distance along the graph).
Each is verified by a wide-window correlative search (:mod:`lidarslam.slam2d.branch_bound`) of a
query submap (the current keyframe and its predecessors) against the candidate's submap (its
neighbouring keyframes), then refined by point-to-line registration. A closure is rejected when
the search scores low, when a distant pose scores almost as well (ambiguity), when the refined fit
has few inliers or a high residual, or when the fit leaves a direction unconstrained (a corridor).
The pipeline applies the last test, consistency with the rest of the graph, after optimising.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_array
from scipy.sparse.csgraph import dijkstra

from lidarslam.geometry import SE2
from lidarslam.slam2d.branch_bound import LikelihoodGrid
from lidarslam.slam2d.config import LoopClosureConfig
from lidarslam.slam2d.graph import Edge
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
    attempts: int = 0
    _cache: OrderedDict[tuple[int, int], tuple[PointMap, LikelihoodGrid]] = field(
        default_factory=OrderedDict, repr=False
    )

    def __getstate__(self) -> dict[str, object]:
        state = dict(self.__dict__)
        state["_cache"] = OrderedDict()
        return state

    def search_radius_m(self, travel_m: float) -> float:
        """The search radius for a candidate ``travel_m`` metres away along the graph."""
        cfg = self.config
        return float(min(cfg.base_radius_m + cfg.radius_per_m * travel_m, cfg.max_radius_m))

    def window_rad(self, travel_m: float) -> float:
        """The heading window for a candidate ``travel_m`` metres away along the graph."""
        cfg = self.config
        return float(min(cfg.base_window_rad + cfg.window_rad_per_m * travel_m, cfg.max_window_rad))

    def candidates(self, poses: list[SE2], current: int, edges: Iterable[Edge]) -> list[tuple[int, float]]:
        """Older keyframes within their search radius of keyframe ``current``, nearest first, spread apart, each
        with its distance from the current one along the pose graph ``edges`` (:func:`travel_between`), metres."""
        cfg = self.config
        last = current - cfg.min_keyframe_gap
        if last <= 0:
            return []
        xy = np.array([[p.x, p.y] for p in poses[:last]])
        here = np.array([poses[current].x, poses[current].y])
        dist = np.hypot(*(xy - here).T)
        if not np.any(dist <= cfg.max_radius_m):
            return []  # nothing within the widest radius: the graph need not be walked
        travel = travel_between(edges, len(poses), current)[:last]
        radius = np.minimum(cfg.base_radius_m + cfg.radius_per_m * travel, cfg.max_radius_m)
        near = np.flatnonzero(dist <= radius)
        order = near[np.argsort(dist[near], kind="stable")]
        picked: list[int] = []
        for k in order:
            if all(abs(int(k) - p) > cfg.submap_half_width for p in picked):
                picked.append(int(k))
            if len(picked) >= cfg.max_candidates:
                break
        return [(k, float(travel[k])) for k in picked]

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
        travel_m: float,
    ) -> LoopCandidateResult:
        """Verify one candidate ``travel_m`` metres from the current keyframe along the graph (its search window).
        ``clouds[k]`` = (points, normals) of keyframe k in its own frame."""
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
            self.search_radius_m(travel_m),
            self.window_rad(travel_m),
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


def fixes_position(edge: Edge) -> bool:
    """Whether ``edge`` holds the relative position in every direction to better than a metre."""
    return bool(np.linalg.eigvalsh(edge.information[:2, :2])[0] > 1.0)


def travel_between(edges: Iterable[Edge], n: int, source: int) -> FloatArray:
    """Metres between keyframe ``source`` and each of the ``n`` keyframes along the pose graph ((n,); inf where no
    path leads): a sequential edge counts its step's length, a closure (or a continued map's tie) that holds the
    position in every direction counts nothing, as the drift it fixed is gone; a corridor closure, which leaves
    the drift along the corridor, and the odometry edges beside the steps are no shortcut (fhw (b), seed 1:
    corridor closures kept the search narrow while the front end drifted 8 m along the building)."""
    edges = list(edges)
    steps = [(e.i, e.j, e.T_i_j.translation_norm) for e in edges if e.kind == "sequential"]
    # A zero would be no edge to the sparse graph: a shortcut gets a length far below any step's.
    steps += [(e.i, e.j, 1e-9) for e in edges if e.kind in ("loop", "session") and fixes_position(e)]
    if not steps:
        out = np.full(n, np.inf)
        out[source] = 0.0
        return out
    i, j, w = (np.array(c) for c in zip(*steps, strict=True))
    graph = coo_array((np.maximum(w, 1e-9), (i, j)), shape=(n, n)).tocsr()
    return np.asarray(dijkstra(graph, directed=False, indices=source), dtype=np.float64)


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
