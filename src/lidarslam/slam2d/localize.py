"""Localization in a saved 2D map, from anywhere: a global search, an ambiguity test, then tracking.

Not told where the robot starts, the localizer searches the whole map (Hess et al. 2016's branch and bound
over the map's likelihood grid, :class:`lidarslam.slam2d.branch_bound.LikelihoodGrid`, every translation
and a full turn) with the last few scans stacked by their odometry into one query. The best pose counts
only when no pose far from it scores nearly as well (a corridor of identical doors, a symmetric room):
"not localized" is an answer, a confident wrong pose is the failure that matters. The pose found is
refined point-to-line against the map's points and must keep a high likelihood, and it is reported only
once the next scans, tracked from it, fit too (a wrong place rarely keeps fitting as the robot moves). Then
each scan is tracked
from the last pose and its odometry step; a run of poor fits (the robot carried elsewhere: a kidnapping)
sends it back to the global search. The map is never changed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lidarslam.geometry import SE2
from lidarslam.slam2d.branch_bound import LikelihoodGrid
from lidarslam.slam2d.localmap import PointMap, register_points, voxel_downsample
from lidarslam.slam2d.mapfile import SavedMap2D

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class LocalizeConfig:
    """The global search, its acceptance tests, and tracking."""

    grid_resolution_m: float = 0.1
    grid_sigma_m: float = 0.1
    query_voxel_m: float = 0.1
    query_scans: int = 10  # scans stacked by their odometry into the global search's query
    global_min_score: float = 0.55
    ambiguity_ratio: float = 0.9  # the best pose's rival (farther than rival_distance_m) must score below this share
    rival_distance_m: float = 1.0
    global_max_nodes: int = 20_000
    # After the point-to-line refinement (on the map's points with normals), the scan's likelihood on the grid of
    # every return of the map: global fix and tracking alike. Not the fit's inlier share: a place mapped from
    # afar or cluttered has returns but few points with normals (orebro: 0.98 likelihood, 24 % inliers).
    min_fit_score: float = 0.6
    max_refine_shift_m: float = 0.3  # the refinement may not wander further from where it started
    max_correspondence_m: float = 0.5
    min_correspondence_m: float = 0.1
    track_voxel_m: float = 0.05
    track_window_m: float = 1.0  # the local search when a tracking fit fails
    track_window_rad: float = 0.5
    lost_after: int = 3  # consecutive poor tracking fits before the global search runs again
    # A global fix is reported once this many following scans tracked from it fit too (a wrong place rarely
    # keeps fitting as the robot moves: orebro, fhw, mit-csail had fixes 4-40 m off that scored unrivalled).
    confirm_scans: int = 2
    # Not found: the global search runs on every scan while its query still grows (the first query_scans), then
    # again only after this much motion by odometry (a radian counting as half a metre) or this many scans (a log
    # going where the map is not would otherwise pay a search of the whole map for every scan).
    retry_m: float = 0.5
    retry_scans: int = 5


@dataclass(frozen=True)
class LocalizedScan:
    """One scan's outcome: ``pose`` in the map frame (None when not localized), how, and how well."""

    pose: SE2 | None
    status: str  # "global" (found by the global search), "tracked", "lost" (tracking failed), "not localized"
    score: float  # the scan's mean likelihood on the map's grid at ``pose``, in [0, 1] (0 without a pose)
    covariance: FloatArray | None = None
    reason: str = ""


@dataclass
class Localizer:
    """Localizes scans (points in the robot frame, with optional odometry poses) in ``map_points``."""

    map_points: PointMap  # points with normals, for the point-to-line refinement
    grid_points: FloatArray  # every return of the map, for the likelihood grid (search and fit score)
    config: LocalizeConfig = field(default_factory=LocalizeConfig)
    pose: SE2 | None = None
    _grid: LikelihoodGrid | None = None
    _history: list[tuple[FloatArray, SE2 | None]] = field(default_factory=list)
    _last_odom: SE2 | None = None
    _poor: int = 0
    _confirming: int = 0  # tracked scans still to fit before the global fix in ``pose`` is reported
    _searching: int = 0  # scans since the last fix or loss, all without one
    _since_search: int = 0  # scans since the last global search
    _moved_m: float = 0.0  # odometry motion since the last global search

    @staticmethod
    def in_map(saved: SavedMap2D, config: LocalizeConfig | None = None, voxel_m: float = 0.05) -> Localizer:
        """A localizer in a saved map: its keyframes' points and normals at their optimised poses."""
        with_normals = PointMap.merge([(kf.pose, kf.points, kf.normals) for kf in saved.keyframes], voxel_m)
        returns = np.vstack([kf.pose.apply(kf.full_points) for kf in saved.keyframes])
        return Localizer(with_normals, returns[voxel_downsample(returns, voxel_m)], config or LocalizeConfig())

    def fresh(self) -> Localizer:
        """A localizer in the same map (the likelihood grid shared) that knows nothing of the scans so far."""
        return Localizer(self.map_points, self.grid_points, self.config, _grid=self._likelihood_grid())

    def localize(self, points: FloatArray, odom: SE2 | None = None, initial: SE2 | None = None) -> LocalizedScan:
        """The map pose of a scan with ``points`` (N, 2, robot frame); ``initial`` skips the global search."""
        cfg = self.config
        step = self._last_odom.between(odom) if (odom is not None and self._last_odom is not None) else None
        self._last_odom = odom
        self._history.append((points, odom))
        del self._history[: -cfg.query_scans]
        if step is not None:
            self._moved_m += step.translation_norm + 0.5 * abs(step.theta)
        if initial is not None:
            self.pose, self._confirming = initial, 0
        if self.pose is not None:
            guess = self.pose @ step if step is not None else self.pose
            fit = self.fit(points, guess) or self._local_search(points, guess)
            if fit is not None:
                self._poor = 0
                self.pose = fit[0]
                if self._confirming > 0:
                    self._confirming -= 1
                    if self._confirming > 0:
                        return LocalizedScan(None, "not localized", 0.0, reason="a fix found, being confirmed")
                    return self._search_again(fit)
                return LocalizedScan(fit[0], "tracked", fit[1], fit[2])
            if self._confirming > 0:
                self.pose, self._confirming = None, 0  # the fix did not hold: search again
                return self._global()
            self._poor += 1
            if self._poor < cfg.lost_after:
                self.pose = guess
                return LocalizedScan(guess, "lost", 0.0, None, "a poor fit: the odometry's pose is kept")
            self.pose = None
            # The scans since tracking failed only: the ones before may lie where the robot was carried from.
            del self._history[: -self._poor]
            self._searching = 0
        return self._global_when_due()

    def _global_when_due(self) -> LocalizedScan:
        """The global search, on every scan while its query grows, then after enough motion (see the config)."""
        cfg = self.config
        self._searching += 1
        self._since_search += 1
        if self._searching > cfg.query_scans and self._since_search < cfg.retry_scans and self._moved_m < cfg.retry_m:
            return LocalizedScan(None, "not localized", 0.0, reason="not found here; searching again after more motion")
        self._since_search, self._moved_m = 0, 0.0
        found = self._global()
        if self.pose is not None:
            self._searching = 0
        return found

    def _global(self) -> LocalizedScan:
        failure, fit = self._search()
        if fit is None:
            assert failure is not None
            return failure
        self.pose = fit[0]
        self._poor = 0
        if self.config.confirm_scans > 0:
            self._confirming = self.config.confirm_scans
            return LocalizedScan(None, "not localized", 0.0, reason="a fix found, being confirmed")
        return LocalizedScan(fit[0], "global", fit[1], fit[2])

    def _search_again(self, fit: tuple[SE2, float, FloatArray, bool]) -> LocalizedScan:
        """A fix that kept fitting while being confirmed, reported only if the global search, its query grown by the
        scans since, finds it again (orebro: a fix 31-40 m off that the first scans preferred kept fitting scan by
        scan, while the grown query scored 0.50-0.65 there and 0.88-0.93 at the true place). Elsewhere: that place
        is confirmed in its turn, unless a distant pose scores nearly as well there (the first search's ambiguity
        test, which the place kept through the confirmation need not pass again)."""
        failure, again = self._search(rival_test=False)
        if again is not None and fit[0].between(again[0]).translation_norm <= self.config.rival_distance_m:
            return LocalizedScan(fit[0], "global", fit[1], fit[2])
        self.pose = None
        if again is None or again[4]:
            return failure if failure is not None else _not_localized("ambiguous: a distant pose scores as well")
        self.pose, self._confirming = again[0], self.config.confirm_scans
        return LocalizedScan(None, "not localized", 0.0, reason="the fix moved as the query grew, being confirmed")

    def _search(
        self, rival_test: bool = True
    ) -> tuple[LocalizedScan | None, tuple[SE2, float, FloatArray, bool, bool] | None]:
        """The global search on the stacked query and the refined fit: (None, fit + (ambiguous,)), or (why not,
        None); without ``rival_test`` an ambiguous best pose is returned, marked."""
        cfg = self.config
        query = self._stacked_query()
        if query.shape[0] < 20 or self.map_points.size < 20:
            return _not_localized("too few points"), None
        grid = self._likelihood_grid()
        lo, hi = self.grid_points.min(axis=0), self.grid_points.max(axis=0)
        centre = 0.5 * (lo + hi)
        found = grid.search(
            query,
            SE2(float(centre[0]), float(centre[1]), 0.0),
            window_m=0.5 * float(np.max(hi - lo)) + cfg.grid_resolution_m,
            window_rad=math.pi,
            min_score=cfg.global_min_score,
            rival_distance_m=cfg.rival_distance_m,
            max_nodes=cfg.global_max_nodes,
        )
        if found is None:
            return _not_localized("no pose scores above the minimum"), None
        ambiguous = found.rival_score > cfg.ambiguity_ratio * found.score
        if ambiguous and rival_test:
            return _not_localized("ambiguous: a distant pose scores as well"), None
        current = self._history[-1][0]
        fit = self.fit(current, found.T_map_query)
        if fit is None:
            return _not_localized("the refined pose scores below the minimum"), None
        if fit[3]:
            return _not_localized("a corridor: the pose along it is undetermined"), None
        return None, (*fit, ambiguous)

    def _local_search(self, points: FloatArray, guess: SE2) -> tuple[SE2, float, FloatArray, bool] | None:
        """A fit from the branch-and-bound search within the tracking window around ``guess`` (a long or fast
        step the point-to-line fit from the guess did not follow)."""
        cfg = self.config
        query = points[voxel_downsample(points, cfg.query_voxel_m)]
        if query.shape[0] < 20:
            return None
        found = self._likelihood_grid().search(
            query, guess, cfg.track_window_m, cfg.track_window_rad, min_score=cfg.global_min_score
        )
        return None if found is None else self.fit(points, found.T_map_query)

    def _stacked_query(self) -> FloatArray:
        """The recent scans in the current scan's frame by their odometry (the current scan alone without it)."""
        points, odom = self._history[-1]
        parts = [points]
        if odom is not None:
            for past, past_odom in self._history[:-1]:
                if past_odom is not None:
                    parts.append(odom.between(past_odom).apply(past))
        stacked = np.vstack(parts)
        return stacked[voxel_downsample(stacked, self.config.query_voxel_m)]

    def _likelihood_grid(self) -> LikelihoodGrid:
        if self._grid is None:
            cfg = self.config
            self._grid = LikelihoodGrid(self.grid_points, cfg.grid_resolution_m, cfg.grid_sigma_m)
        return self._grid

    def fit(self, points: FloatArray, guess: SE2) -> tuple[SE2, float, FloatArray, bool] | None:
        """The point-to-line fit of ``points`` (robot frame) to the map from ``guess``: (pose, likelihood score,
        covariance, degenerate), or None when it wanders off or scores below the minimum."""
        cfg = self.config
        thin = points[voxel_downsample(points, cfg.track_voxel_m)]
        if thin.shape[0] < 20:
            return None
        match = register_points(
            self.map_points, thin, guess,
            max_correspondence_m=cfg.max_correspondence_m, min_correspondence_m=cfg.min_correspondence_m,
        )  # fmt: skip
        if guess.between(match.T_ref_cur).translation_norm > cfg.max_refine_shift_m:
            return None
        score = self._likelihood_grid().score(points[voxel_downsample(points, cfg.query_voxel_m)], match.T_ref_cur)
        if score < cfg.min_fit_score:
            return None
        return match.T_ref_cur, score, match.covariance, match.degenerate


def _not_localized(reason: str) -> LocalizedScan:
    return LocalizedScan(None, "not localized", 0.0, reason=reason)
