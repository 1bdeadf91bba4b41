"""Localization in a saved 2D map, from anywhere: a global search, an ambiguity test, then tracking.

Not told where the robot starts, the localizer searches the whole map (Hess et al. 2016's branch and bound
over the map's likelihood grid, :class:`lidarslam.slam2d.branch_bound.LikelihoodGrid`, every translation
and a full turn) with the last few scans stacked into one query, each joined to the last by registering it
from the odometry's step (the odometry's step alone where that fails). The best pose counts only when no
pose at a distinct place scores nearly as well (a corridor of identical doors, a symmetric room): a rival
is a leaf of the search far from the best that a valley of the likelihood separates from it (not a slope of
the same corridor) and that does not leave clearly more of the query unexplained. "Not localized" is an
answer, a confident wrong pose is the failure that matters. The pose found is refined point-to-line on the
stacked scans (along a corridor, where that fit is weak, placed by the likelihood if it peaks), then on the
current scan, and must keep a high likelihood; it is reported only once the next scans, tracked from it,
fit too and the search, its query grown by them, finds it again with no rival (a wrong place rarely keeps
fitting as the robot moves). Then each scan is tracked from the last pose and its odometry step (a scan that
does not fit from there but registers onto the last scan is not searched for elsewhere: the robot is leaving the
map, not jumping); a run of poor fits (the robot gone where the map does not reach, or carried elsewhere: a
kidnapping) sends it back to the global search. A fix found then far from where the odometry carried the lost
pose (a jump: more often a twin of the unmapped place than a kidnapping) is reported only once more scans have
fitted it. The map is never changed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lidarslam.geometry import SE2
from lidarslam.slam2d.branch_bound import LikelihoodGrid, SearchResult
from lidarslam.slam2d.localmap import PointMap, estimate_normals, register_points, voxel_downsample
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
    # ... or leave this many times the best pose's share of the query unexplained (1 - score): near a perfect fit
    # the likelihood's ratio says little (aces' corridors: 0.98 at the place, 0.93 in a corridor 10 m and 90° off).
    misfit_ratio: float = 2.0
    misfit_margin: float = 0.03  # ... and score this much below it (a perfect fit's twin scores 0.998 against 1.0)
    # While searching, each scan is joined to the last by registering it from the odometry's step: kept if this
    # share of it fits within min_correspondence_m, not degenerate, and within these of the odometry's step.
    join_min_inliers: float = 0.5
    join_max_m: float = 0.5
    join_max_rad: float = 0.35
    rival_distance_m: float = 1.0
    # The search's best leaves far from the best pose that are checked as rivals. One joined to the best pose by a
    # path of poses all scoring at least ridge_share of its own score is the same place (a corridor's slope: aces'
    # and orebro's corridors scored 0.90-0.96 of the best 1 m along them), not a rival.
    rival_leaves: int = 32
    ridge_share: float = 0.95
    ridge_step_m: float = 0.1
    # A fit whose point-to-line constraint is weak along one direction (a corridor) is placed along it by the
    # likelihood of the stacked scans, if that peaks: weak_axis_m from the best offset on either side, it scores
    # weak_axis_drop less (orebro's cluttered corridors: 0.87 -> 0.78-0.80 at 0.3 m; aces' bare ones 0.99 -> 0.96).
    weak_axis_m: float = 0.3
    weak_axis_drop: float = 0.05
    # The global search takes the nodes of a level this many at a time, best first, and drops none that could
    # hold the best pose (capped at this many, it missed mit-csail's true place: 0.96 there, 0.73 found 16 m off).
    global_max_nodes: int = 20_000
    # After the point-to-line refinement (on the map's points with normals), the scan's likelihood on the grid of
    # every return of the map: global fix and tracking alike. Not the fit's inlier share: a place mapped from
    # afar or cluttered has returns but few points with normals (orebro: 0.98 likelihood, 24 % inliers).
    min_fit_score: float = 0.6
    max_refine_shift_m: float = 0.3  # the refinement may not wander further from where it started
    refine_max_loss: float = 0.004  # nor fit the current scan worse than the global search's pose by more than this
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
    # again only once this many scans have renewed half the query and the robot has moved this much by odometry
    # (a radian counting as half a metre; standing still the query shows nothing new). Not "either": the radish
    # logs move ~1 m a scan, and edmonton's second half off its first half's map paid a search of the whole map
    # on 56 of its first 60 scans (147.6 s continued, against 5.3 s for the single run).
    retry_m: float = 0.5
    retry_scans: int = 5
    # A confirmed fix is reported only once it is settled: no pose farther than settle_m from it (within
    # settle_window_m and settle_window_deg) fits the current scan or the stacked query within settle_drop of its
    # likelihood. Otherwise it is tracked and searched again scan by scan. The near misses of 10-21 cm were fixes
    # whose doubt reached that far: along a corridor the point-to-line fit barely held (fhw: a pose 0.23 m along
    # it fit the scan as well), a better-fitting pose 14 cm away (orebro's first scan: 0.928 against 0.874), the
    # stack preferring a pose 12 cm along the corridor (aces: +0.043); right fixes' doubt reached 0.03-0.13 m.
    settle_m: float = 0.15
    settle_drop: float = 0.005
    settle_window_m: float = 0.3
    settle_step_m: float = 0.03
    settle_window_deg: float = 1.0
    # ... and no pose turned by these (degrees, either way; shifted within settle_window_m) fits settle_turn_gain
    # better: a fix whose heading is wrong beyond the window's turns is in doubt as far as the window reaches
    # (mit-csail: a fix 3.2 deg off reported, the current scan fitting 0.046-0.065 better turned by 2-4 deg; at right
    # fixes turned poses fit at most 0.008 better: a short scan's heading is loose, within settle_drop is not enough).
    settle_turns_deg: tuple[float, ...] = (2.0, 3.0, 4.0)
    settle_turn_gain: float = 0.02
    # A jump: a candidate fix farther than jump_m + jump_share * the motion since from where the odometry carried the
    # pose when tracking was lost. A run of poor fits is the robot gone where the map does not reach far more often
    # than carried off; a twin of the place it went to then fits the scans there (intel's second half in its first
    # half's map: places 27.8 and 28.6 m off fit 0.84-0.91 and 0.62-0.77 while the odometry's pose stayed within
    # 6 cm of the truth). A jump confirmed (and found again by the search) is reported only once this many more
    # tracked scans fit it too: the twins kept fitting 0 and 5 scans beyond their confirmation, then no more.
    jump_m: float = 1.0
    jump_share: float = 0.1
    jump_hold_scans: int = 10


@dataclass(frozen=True)
class LocalizedScan:
    """One scan's outcome: ``pose`` in the map frame (None when not localized), how, and how well."""

    pose: SE2 | None
    status: str  # "global" (found by the global search), "tracked", "lost" (tracking failed), "not localized"
    score: float  # the scan's mean likelihood on the map's grid at ``pose``, in [0, 1] (0 without a pose)
    covariance: FloatArray | None = None
    reason: str = ""

    @property
    def fixed(self) -> SE2 | None:
        """The pose when the scan is localized (found by the global search or tracked), else None."""
        return self.pose if self.status in ("global", "tracked") else None


@dataclass
class Localizer:
    """Localizes scans (points in the robot frame, with optional odometry poses) in ``map_points``."""

    map_points: PointMap  # points with normals, for the point-to-line refinement
    grid_points: FloatArray  # every return of the map, for the likelihood grid (search and fit score)
    config: LocalizeConfig = field(default_factory=LocalizeConfig)
    pose: SE2 | None = None
    _grid: LikelihoodGrid | None = None
    _history: list[tuple[FloatArray, SE2]] = field(default_factory=list)  # recent scans, chained poses
    _last_odom: SE2 | None = None
    _poor: int = 0
    _unbroken: int = 0  # the latest scans tracked in a chain without a break (see _refit), this one included
    _confirming: int = 0  # tracked scans still to fit before the global fix in ``pose`` is reported
    _holding: int = 0  # tracked scans still to fit before a confirmed jump in ``pose`` is reported
    _searching: int = 0  # scans since the last fix reported or the loss, all without one (candidates too)
    _since_search: int = 0  # scans since the last global search (the confirmation's re-search too)
    _moved_m: float = 0.0  # odometry motion since the last global search
    _reckoned: SE2 | None = None  # since tracking was lost: its last pose carried on by each scan's step (a jump)
    _reckoned_m: float = 0.0  # the motion since (a radian as half a metre)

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
        self._since_search += 1
        found = self._localize(points, odom, initial)
        # Counted until a fix is reported, not reset by a candidate: off the map (edmonton's second half in its first
        # half's map) wrong candidates kept turning up, each restarting a search on every scan (56 in 60 scans).
        self._searching = 0 if found.fixed is not None else self._searching + 1
        if found.fixed is not None:
            self._reckoned = None
        return found

    def _localize(self, points: FloatArray, odom: SE2 | None, initial: SE2 | None) -> LocalizedScan:
        cfg = self.config
        step = self._last_odom.between(odom) if (odom is not None and self._last_odom is not None) else None
        self._last_odom = odom
        tracking = self.pose is not None and initial is None
        if not tracking:
            self._extend(points, self._joined(points, step))
        if step is not None:
            self._moved_m += step.translation_norm + 0.5 * abs(step.theta)
        if initial is not None:
            self.pose, self._confirming = initial, 0
        if self.pose is not None:
            before = self.pose
            guess = self.pose @ step if step is not None else self.pose
            fit = self.fit(points, guess)
            if fit is None and tracking:
                fit, guess = self._refit(points, step, guess)
            elif fit is None:
                fit = self._local_search(points, guess)
            if tracking:
                self._extend(points, before.between(fit[0] if fit is not None else guess))
            self._unbroken += 1
            if fit is not None:
                self._poor = 0
                self.pose = fit[0]
                if self._confirming > 0:
                    self._confirming -= 1
                    if self._confirming > 0:
                        return LocalizedScan(None, "not localized", 0.0, reason="a fix found, being confirmed")
                    return self._search_again(fit)
                if self._holding > 0:
                    self._holding -= 1
                    if self._holding > 0:
                        return _not_localized("a jump from where tracking was lost, being confirmed")
                    return LocalizedScan(fit[0], "global", fit[1], fit[2])
                return LocalizedScan(fit[0], "tracked", fit[1], fit[2])
            if self._confirming > 0 or self._holding > 0:
                self.pose, self._confirming, self._holding = None, 0, 0  # the fix did not hold: search when due
                return self._global_when_due()
            self._poor += 1
            if self._poor < cfg.lost_after:
                self.pose = guess
                return LocalizedScan(guess, "lost", 0.0, None, "a poor fit: the pose carried on by the step")
            self.pose = None
            # The scans before a break in the chain (a scan that did not register onto the last one) may lie where
            # the robot was carried from: the query keeps the scans since. Without a break the robot only went
            # where the map does not reach (intel's second half, scans 602-604 in its first half's map), and the
            # scans before it, on the map, keep a place that fits the scans off it alone out of the query (it fit
            # them at 0.87-0.90 for three scans, 27.8 m from the robot, and was reported at scan 606).
            del self._history[: -max(self._poor, self._unbroken)]
            self._searching = 0
            self._reckoned, self._reckoned_m = guess, 0.0
        return self._global_when_due()

    def _extend(self, points: FloatArray, step: SE2 | None) -> None:
        """The scan appended to the recent ones, ``step`` from the last (None: the chain starts again with it)."""
        if self._reckoned is not None:
            self._reckoned = None if step is None else self._reckoned @ step
            if step is not None:
                self._reckoned_m += step.translation_norm + 0.5 * abs(step.theta)
        if step is None or not self._history:
            self._history.clear()
            self._history.append((points, SE2(0.0, 0.0, 0.0)))
            return
        self._history.append((points, self._history[-1][1] @ step))
        del self._history[: -self.config.query_scans]

    def _refit(
        self, points: FloatArray, odom_step: SE2 | None, guess: SE2
    ) -> tuple[tuple[SE2, float, FloatArray, bool] | None, SE2]:
        """A tracked scan that did not fit the map from the odometry's ``guess``: (fit or None, the pose it is kept
        at), from the tracking window's search. If the scan registers onto the last one, the robot moved by that
        step: the fit is searched from there and may not leave it by more than max_refine_shift_m (else none: the
        map does not explain the scan, the robot is leaving the map, not jumping). Intel's second half, leaving its
        first half's map, jumped 0.9, 2.2 and 1.6 m (scans 533-535) to poses the window's search scored 0.62-0.79,
        the truth 0.56-0.18; freiburg-079's scan 2522, a fit from 4 cm off that scored under the minimum, was found
        by it 5 cm from the truth. Only a scan that breaks the chain (a step the odometry missed) is searched for
        in the whole window."""
        assert self.pose is not None
        step = self._registered_step(points, odom_step)
        if step is None:
            self._unbroken = 0
            return self._local_search(points, guess), guess
        guess = self.pose @ step
        fit = self.fit(points, guess) or self._local_search(points, guess)
        if fit is not None and guess.between(fit[0]).translation_norm > self.config.max_refine_shift_m:
            fit = None
        return fit, guess

    def _joined(self, points: FloatArray, odom_step: SE2 | None) -> SE2 | None:
        """The step from the last scan to this one while searching: the scan registered onto the last one from the
        odometry's step (mit-csail's odometry: 10 deg off in turns, still while the robot moves 0.2 m a scan), the
        odometry's step where that fails, None without either."""
        step = self._registered_step(points, odom_step)
        return step if step is not None else odom_step

    def _registered_step(self, points: FloatArray, odom_step: SE2 | None) -> SE2 | None:
        """The scan registered onto the last one from the odometry's step (no motion without one), or None where
        that fails: too few points, too few within min_correspondence_m, degenerate, or far from the odometry."""
        cfg = self.config
        if not self._history:
            return None
        last = self._history[-1][0]
        guess = odom_step if odom_step is not None else SE2(0.0, 0.0, 0.0)
        normals, ok = estimate_normals(last, 3)
        thin = points[voxel_downsample(points, cfg.track_voxel_m)]
        if int(ok.sum()) < 20 or thin.shape[0] < 20:
            return None
        match = register_points(
            PointMap(last[ok], normals[ok]), thin, guess,
            max_correspondence_m=cfg.max_correspondence_m, min_correspondence_m=cfg.min_correspondence_m,
        )  # fmt: skip
        off = guess.between(match.T_ref_cur)
        if (
            match.score < cfg.join_min_inliers
            or match.degenerate
            or off.translation_norm > cfg.join_max_m
            or abs(off.theta) > cfg.join_max_rad
        ):
            return None
        return match.T_ref_cur

    def _global_when_due(self) -> LocalizedScan:
        """The global search, on every scan while its query grows, then once it is half new (see the config)."""
        cfg = self.config
        if self._searching >= cfg.query_scans and (self._since_search < cfg.retry_scans or self._moved_m < cfg.retry_m):
            return LocalizedScan(None, "not localized", 0.0, reason="not found here; searching again after more motion")
        return self._global()

    def _global(self) -> LocalizedScan:
        self._since_search, self._moved_m = 0, 0.0
        failure, fit, _ = self._search()
        if fit is None:
            assert failure is not None
            return failure
        self.pose = fit[0]
        self._poor = 0
        if self.config.confirm_scans > 0:
            self._confirming = self.config.confirm_scans
            return LocalizedScan(None, "not localized", 0.0, reason="a fix found, being confirmed")
        return self._report(fit)

    def _report(self, fit: tuple[SE2, float, FloatArray, bool, bool]) -> LocalizedScan:
        """A confirmed fix, reported, or held for ``jump_hold_scans`` more tracked scans if it is a jump from where
        tracking was lost (see ``jump_m``)."""
        cfg = self.config
        if self._reckoned is not None and cfg.jump_hold_scans > 0:
            jump_m = self._reckoned.between(fit[0]).translation_norm
            if jump_m > cfg.jump_m + cfg.jump_share * self._reckoned_m:
                self._holding = cfg.jump_hold_scans
                return _not_localized(f"a jump of {jump_m:.1f} m from where tracking was lost, being confirmed")
        return LocalizedScan(fit[0], "global", fit[1], fit[2])

    def _search_again(self, fit: tuple[SE2, float, FloatArray, bool]) -> LocalizedScan:
        """A fix that kept fitting while being confirmed, reported only if the global search, its query grown by the
        scans since, finds it again (orebro: a fix 31-40 m off that the first scans preferred kept fitting scan by
        scan, while the grown query scored 0.50-0.65 there and 0.88-0.93 at the true place), and only once no rival
        scores nearly as well (until then it is tracked and searched again scan by scan). Elsewhere: that place is
        confirmed in its turn, unless a distant pose scores nearly as well there."""
        self._since_search, self._moved_m = 0, 0.0
        failure, again, leaf = self._search(rival_test=False)
        if again is None and leaf is not None and fit[0].between(leaf).translation_norm <= self.config.rival_distance_m:
            # Found again here, its refinement refused (a corridor, or a loss on the current scan that right fixes
            # showed too: fhw's true poses fit the current scan up to 0.06 worse than the search's leaf): not a
            # sign of another place, so the fix stays tracked and is searched again on the next scan.
            assert failure is not None
            self._confirming = 1
            return _not_localized(f"found again but {failure.reason}; the fix is being confirmed")
        if again is not None and fit[0].between(again[0]).translation_norm <= self.config.rival_distance_m:
            self.pose = again[0]  # refined on the grown query: the tracked pose may carry the first fit's error
            if again[4]:  # a twin still scores as well (mit-csail: 0.975 against 0.970 13.6 m away): wait
                self._confirming = 1
                return _not_localized("ambiguous: a distant pose scores as well; the fix is being confirmed")
            doubt_m = self.doubt_m(again[0])
            if doubt_m > self.config.settle_m:  # a corridor or a better fit nearby: wait for the scans to settle it
                self._confirming = 1
                return _not_localized(f"unsettled: a pose {doubt_m:.2f} m away fits as well; being confirmed")
            return self._report(again)
        self.pose = None
        if again is None or again[4]:
            return failure if failure is not None else _not_localized("ambiguous: a distant pose scores as well")
        self.pose, self._confirming = again[0], self.config.confirm_scans
        return LocalizedScan(None, "not localized", 0.0, reason="the fix moved as the query grew, being confirmed")

    def doubt_m(self, pose: SE2) -> float:
        """How far the doubt of a fix at ``pose`` reaches on the current scan and the stacked query (metres; see
        :func:`doubt_m`)."""
        cfg, current = self.config, self._history[-1][0]
        scans = [current[voxel_downsample(current, cfg.query_voxel_m)], self._stacked_query()]
        return doubt_m(self._likelihood_grid(), scans, pose, cfg)

    def _search(
        self, rival_test: bool = True
    ) -> tuple[LocalizedScan | None, tuple[SE2, float, FloatArray, bool, bool] | None, SE2 | None]:
        """The global search on the stacked query and the refined fit: (None, fit + (ambiguous,), the search's
        pose), or (why not, None, the search's pose where its refinement was refused, else None); without
        ``rival_test`` an ambiguous best pose is returned, marked."""
        cfg = self.config
        query = self._stacked_query()
        if query.shape[0] < 20 or self.map_points.size < 20:
            return _not_localized("too few points"), None, None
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
            rivals=cfg.rival_leaves,
            exact=True,
        )
        if found is None:
            return _not_localized("no pose scores above the minimum"), None, None
        ambiguous = self._has_rival(query, found)
        if ambiguous and rival_test:
            return _not_localized("ambiguous: a distant pose scores as well"), None, None
        fit = self._refine_found(found.T_map_query)
        if fit is None:
            return _not_localized("the refined pose scores below the minimum"), None, found.T_map_query
        if fit[3]:
            return _not_localized("a corridor: the pose along it is undetermined"), None, found.T_map_query
        return None, (*fit, ambiguous), found.T_map_query

    def _has_rival(self, query: FloatArray, found: SearchResult) -> bool:
        """Whether a pose far from the best scores nearly as well (``ambiguity_ratio``) at a distinct place: one
        that a valley separates from the best, not a slope of the same ridge."""
        cfg = self.config
        for pose, score in found.rivals:
            if score <= cfg.ambiguity_ratio * found.score:
                break
            if _worse_fit(score, found.score, cfg):
                continue
            if self._path_min(query, found.T_map_query, pose) < cfg.ridge_share * score:
                return True
        return False

    def _path_min(self, query: FloatArray, a: SE2, b: SE2) -> float:
        """The lowest likelihood of ``query`` on the straight path of poses from ``a`` to ``b`` (ends excluded)."""
        step = a.between(b)
        far = float(np.percentile(np.hypot(query[:, 0], query[:, 1]), 90))
        length = math.hypot(b.x - a.x, b.y - a.y) + far * abs(step.theta)
        n = max(2, math.ceil(length / self.config.ridge_step_m))
        grid = self._likelihood_grid()
        dtheta = math.remainder(b.theta - a.theta, 2.0 * math.pi)
        scores = [
            grid.score(query, SE2(a.x + t * (b.x - a.x), a.y + t * (b.y - a.y), a.theta + t * dtheta))
            for t in np.arange(1, n) / n
        ]
        return min(scores)

    def _refine_found(self, guess: SE2) -> tuple[SE2, float, FloatArray, bool] | None:
        """The global search's pose refined on the stacked scans (a corridor's ends and doors in the earlier
        scans fix the pose along it), placed along a weak direction by the likelihood (orebro's corridors,
        degenerate for the point-to-line fit, were found but never reported), then refined on the current scan
        alone from there unless that alone is degenerate."""
        stacked = self.fit(self._stacked(self.config.track_voxel_m), guess)
        if stacked is not None and stacked[3]:
            stacked = self._along_weak_axis(stacked)
        if stacked is None or stacked[3]:
            return stacked
        alone = self.fit(self._history[-1][0], stacked[0])
        refined = stacked if alone is None or alone[3] else alone
        # The current scan must fit the refined pose nearly as well as the search's: a stack joined wrong in a turn
        # on the spot (orebro's start, 13 cm) or a slide along a corridor (aces, 10 cm) fit it 0.006 worse; right
        # fixes (mit-csail) from 0.0025 worse to 0.035 better.
        current, grid = self._history[-1][0], self._likelihood_grid()
        worse = grid.score_smooth(current, guess) - grid.score_smooth(current, refined[0])
        return refined if worse <= self.config.refine_max_loss else None

    def _along_weak_axis(self, fit: tuple[SE2, float, FloatArray, bool]) -> tuple[SE2, float, FloatArray, bool]:
        """A degenerate fit moved along its weakest direction to the stacked scans' likelihood peak, no longer
        degenerate if the likelihood falls off on both sides of it (see ``weak_axis_m``); else as it was."""
        cfg = self.config
        pose = fit[0]
        axis = np.linalg.eigh(fit[2][:2, :2])[1][:, -1]
        reach = 2.0 * cfg.weak_axis_m
        offsets = np.linspace(-reach, reach, 2 * round(reach / 0.02) + 1)
        query, grid = self._stacked_query(), self._likelihood_grid()
        shifted = [SE2(pose.x + d * axis[0], pose.y + d * axis[1], pose.theta) for d in offsets]
        scores = np.array([grid.score_smooth(query, p) for p in shifted])
        k = int(np.argmax(scores))
        side = round(cfg.weak_axis_m / 0.02)
        if not side <= k < offsets.size - side:
            return fit
        if max(scores[k - side], scores[k + side]) > scores[k] - cfg.weak_axis_drop:
            return fit
        return shifted[k], float(scores[k]), fit[2], False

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
        return self._stacked(self.config.query_voxel_m)

    def _stacked(self, voxel_m: float) -> FloatArray:
        """The recent scans in the current scan's frame by their chained steps (see :meth:`_joined`)."""
        points, local = self._history[-1]
        parts = [points] + [local.between(past_local).apply(past) for past, past_local in self._history[:-1]]
        stacked = np.vstack(parts)
        return stacked[voxel_downsample(stacked, voxel_m)]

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


def doubt_m(grid: LikelihoodGrid, scans: list[FloatArray], pose: SE2, config: LocalizeConfig) -> float:
    """The farthest distance from ``pose`` (metres, within ``config.settle_window_m``) of a pose, turned by up to
    ``settle_window_deg`` too, where one of ``scans`` ((N, 2) each, robot frame) fits the smooth likelihood within
    ``settle_drop`` of its fit at ``pose``: along a corridor the window's reach, in a corner a few centimetres. A
    pose turned by one of ``settle_turns_deg`` fitting ``settle_turn_gain`` better puts it at the window's reach."""
    steps = np.arange(-config.settle_window_m, config.settle_window_m + 1e-9, config.settle_step_m)
    gx, gy = np.meshgrid(steps, steps, indexing="ij")
    offsets = np.column_stack((gx.ravel(), gy.ravel()))
    distance = np.hypot(offsets[:, 0], offsets[:, 1])
    dthetas = np.radians(np.linspace(-config.settle_window_deg, config.settle_window_deg, 5))
    turns = np.radians(np.concatenate([-np.asarray(config.settle_turns_deg), np.asarray(config.settle_turns_deg)]))
    doubt = 0.0
    for points in scans:
        if points.shape[0] == 0:
            continue
        here = grid.score_smooth(points, pose)
        near = (grid.score_smooth_near(points, pose, offsets, dthetas) >= here - config.settle_drop).any(axis=0)
        doubt = max(doubt, float(distance[near].max()))
        turned = grid.score_smooth_near(points, pose, offsets, turns) if turns.size else np.zeros((0, 0))
        if bool((turned >= here + config.settle_turn_gain).any()):
            doubt = max(doubt, config.settle_window_m)
    return doubt


def _not_localized(reason: str) -> LocalizedScan:
    return LocalizedScan(None, "not localized", 0.0, reason=reason)


def _worse_fit(score: float, best: float, cfg: LocalizeConfig) -> bool:
    """Whether a pose scoring ``score`` leaves clearly more of the query unexplained than one scoring ``best``."""
    return 1.0 - score >= cfg.misfit_ratio * (1.0 - best) and best - score >= cfg.misfit_margin
