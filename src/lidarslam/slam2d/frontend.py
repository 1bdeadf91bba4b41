"""The front end: each scan registered against a local map of recent keyframes.

The prediction comes from the odometry when the log has it and the step is plausible (mit-csail's
odometry turns up to 85° in 0.2 s where the scans show half of that), from a constant-velocity model
otherwise. The plausible odometry also enters the registration as a weighted prior. When the
point-to-line registration fits poorly (too few inliers) a correlative branch-and-bound search over
a wider window around the prediction (:class:`lidarslam.scan2d.correlative.CorrelativeMatcher`)
restarts it. With ``feature_initial`` the project's feature matcher (lines and corners against the local
map's) gives the registration its first guess instead of the prediction; it is off by default, since on
mit-csail it changed the relation errors by under 1 % at twice the front end's time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import LidarSlamError
from lidarslam.geometry import SE2
from lidarslam.scan2d import MatchResult
from lidarslam.scan2d.correlative import CorrelativeConfig, CorrelativeMatcher
from lidarslam.scan2d.feature_matcher import match_features
from lidarslam.scan2d.features import FeatureSet, extract_features
from lidarslam.slam2d.config import FrontEndConfig
from lidarslam.slam2d.localmap import PointMap, PosePrior, prior_information, register_points
from lidarslam.slam2d.motion_model import MotionModel, OdometryCalibration

FloatArray = NDArray[np.float64]
# A fit held along a corridor may lose a few inliers to the one that slid (it fits the doors a step off); more
# than this and the hold is the worse explanation of the scan.
_HOLD_SCORE_MARGIN = 0.05


@dataclass(frozen=True)
class TrackResult:
    """The world pose of one scan and how it was found.

    method: "first", "map" (registration from the prediction), "fallback" (after the correlative search),
    "odometry" (no fit was good enough; the plausible odometry step is kept) or "predicted" (no odometry, and
    no map to register against yet or nothing fits: the constant-velocity guess).
    odometry: "used", "jump" (implausible step, ignored), "stalled" (the reading stood still while the robot
    moved: no news, as "absent"), "absent".
    """

    T_world_scan: SE2
    covariance: FloatArray
    score: float
    method: str
    odometry: str
    match: MatchResult | None = None


@dataclass
class FrontEnd:
    """Scan-to-local-map tracking. State is plain numpy/python so the whole front end pickles."""

    config: FrontEndConfig
    local_map: PointMap | None = None
    last_pose: SE2 | None = None
    last_stamp: float | None = None
    last_odom: SE2 | None = None
    velocity: FloatArray = field(default_factory=lambda: np.zeros(3))
    odometry_jumps: int = 0
    odometry_stalled_scans: int = 0
    fallbacks: int = 0
    poor_matches: int = 0
    last_match_covariance: FloatArray = field(default_factory=lambda: np.diag([1e-4, 1e-4, 1e-6]))
    local_features: FeatureSet | None = None
    feature_guesses: int = 0
    motion_model: MotionModel | None = None
    calibration: OdometryCalibration = field(default_factory=OdometryCalibration)
    # The last pose was kept beyond the gate from its prediction: the world-frame move from that pose back to its
    # prediction (None: it was not).
    _off_prediction: SE2 | None = None
    # While the odometry's reading stands still although the robot moves (a dropped or late odometry message:
    # mit-csail's reading froze three times for 4 scans while the robot turned up to 85 deg, then caught up in
    # one step): the pose and stamp of the last scan its reading belongs to. The step that ends the stall is
    # the odometry's motion since then, laid from there.
    _stall: tuple[SE2, float] | None = None
    corrected_odom: SE2 | None = None  # the odometry chained from its steps with the calibration's correction
    # Where the first scan starts (a run continuing a saved map: its pose there, registered against the local map
    # before it is kept); None: at the origin.
    start_pose: SE2 | None = None
    _grid: CorrelativeMatcher | None = field(default=None, repr=False)

    def __getstate__(self) -> dict[str, object]:
        state = dict(self.__dict__)
        state["_grid"] = None
        return state

    def set_local_map(self, local_map: PointMap) -> None:
        """Replace the local map (world frame); the fallback's likelihood grid is rebuilt on demand."""
        self.local_map = local_map
        self._grid = None

    def reanchor(self, T_world_scan: SE2) -> None:
        """Move the last tracked pose (after the graph moved its keyframe), and with it a stalled odometry's pose and
        the way back to a prediction the pose was kept off."""
        if self.last_pose is not None:
            moved = T_world_scan @ self.last_pose.inverse()
            if self._stall is not None:
                self._stall = (moved @ self._stall[0], self._stall[1])
            if self._off_prediction is not None:
                self._off_prediction = moved @ self._off_prediction @ moved.inverse()
        self.last_pose = T_world_scan

    @property
    def odometry_stalled(self) -> bool:
        """Whether the odometry's reading stood still at the last scan while the robot moved (see ``_stall``)."""
        return self._stall is not None

    def refit_last(self, points: FloatArray, previous: SE2, previous_stamp: float) -> SE2:
        """The last tracked scan registered again from its pose with ``points`` (N, 2, base frame; the same
        returns, now moved to one instant by the tracked motion), without a prior: the prediction has had its
        say in the first fit, this one is the scan's own (on hokuyo-urg-mines the odometry prior again made
        the map's walls 6.7 cm thick, against 6.2 without it and 6.4 with no de-skew). The fit is kept when it
        holds (enough inliers, not degenerate: in a corridor the prior's pose stays), and the velocity becomes
        the step from ``previous`` (the pose before, at ``previous_stamp``) to it; returns the last pose."""
        assert self.last_pose is not None and self.last_stamp is not None and self.local_map is not None
        match = self._register(points, self.last_pose, None)
        if match.degenerate or match.score < self.config.min_inlier_fraction:
            return self.last_pose
        self.last_pose = match.T_ref_cur
        if self.last_stamp > previous_stamp:
            self.velocity = self._plausible_velocity(previous.between(self.last_pose), self.last_stamp - previous_stamp)
        return self.last_pose

    def predicted_twist(self, stamp: float, odom: SE2 | None) -> FloatArray:
        """(vx, vy, omega) of the predicted step to ``stamp`` in the last pose's frame (m/s, rad/s); 0 if unknown.

        The plausible odometry's step, else the constant-velocity model (an odometry jump is not trusted).
        """
        if self.last_pose is None or self.last_stamp is None or stamp <= self.last_stamp:
            return np.zeros(3)
        predicted, status, _ = self._predict(stamp, odom, count_jumps=False)
        if status != "used":
            return self.velocity.copy()
        return self.last_pose.between(predicted).as_vector() / (stamp - self.last_stamp)

    def _predict(self, stamp: float, odom: SE2 | None, *, count_jumps: bool = True) -> tuple[SE2, str, float]:
        """Predicted world pose, the odometry status, and the odometry's turn of this step (rad)."""
        assert self.last_pose is not None
        dt = stamp - self.last_stamp if self.last_stamp is not None else 0.0
        v = SE2.from_vector(self.velocity * dt) if dt > 0 else SE2.identity()
        if odom is not None and self.last_odom is not None and self.config.use_odometry:
            if self._stalled(odom):
                return self.last_pose @ v, "stalled", 0.0
            step = self.last_odom.between(odom)
            base, base_stamp = self._odometry_base()  # the pose the reading before this one belongs to
            dt = stamp - base_stamp
            # A jump is a step both large and implausibly fast; without usable stamps no step is judged.
            cfg = self.config
            fast = step.translation_norm > cfg.odom_max_step_m and step.translation_norm > cfg.odom_max_speed_mps * dt
            spin = abs(step.theta) > cfg.odom_max_step_rad and abs(step.theta) > cfg.odom_max_turn_rate_rps * dt
            corrected = self.calibration.correct(step)
            # The step that ends a stall is a guess, not a prior: a stream that dropped readings may catch up in
            # parts (mit-csail 802-803: the position one scan, the heading the next).
            if self._stall is None and (dt <= 0.0 or not (fast or spin)):
                return base @ corrected, "used", step.theta
            self.odometry_jumps += int(count_jumps)
            return base @ corrected, "jump", step.theta
        return self.last_pose @ v, "absent", 0.0

    def _stalled(self, odom: SE2) -> bool:
        """Whether the stall goes on: ``odom`` repeats the reading the stall froze at."""
        return self._stall is not None and self._repeats(odom)

    def _repeats(self, odom: SE2) -> bool:
        """Whether ``odom`` is the last reading again."""
        assert self.last_odom is not None
        step = self.last_odom.between(odom)
        return step.translation_norm <= _UNCHANGED and abs(step.theta) <= _UNCHANGED

    def _may_stall(self, stamp: float, odom: SE2 | None, odom_status: str) -> bool:
        """Whether this scan may start a stall: the odometry used repeats its reading while the tracked motion over
        the scan's gap is at least ``_MOVING_M`` or ``_MOVING_RAD`` (a robot that stops keeps its reading too)."""
        if odom_status != "used" or odom is None or self.last_odom is None or not self._repeats(odom):
            return False
        dt = stamp - self.last_stamp if self.last_stamp is not None else 0.0
        return dt > 0.0 and (
            math.hypot(self.velocity[0], self.velocity[1]) * dt >= _MOVING_M
            or abs(self.velocity[2]) * dt >= _MOVING_RAD
        )

    def _odometry_base(self) -> tuple[SE2, float]:
        """(pose, stamp) of the scan the last odometry reading belongs to: the last scan, or a stall's start."""
        assert self.last_pose is not None and self.last_stamp is not None
        return self._stall if self._stall is not None else (self.last_pose, self.last_stamp)

    def predict_only(self, stamp: float, odom: SE2 | None) -> SE2:
        """Advance by the prediction alone (a scan too sparse to register); the covariance grows."""
        if self.last_pose is None:
            first = self.start_pose or SE2.identity()
            self._advance(first, stamp, odom)
            return first
        predicted, _, _ = self._predict(stamp, odom)
        self.last_match_covariance = np.diag([0.1**2, 0.1**2, 0.05**2])
        self._advance(predicted, stamp, odom)
        return predicted

    def track(self, points: FloatArray, stamp: float, odom: SE2 | None) -> TrackResult:
        """World pose of a scan with ``points`` (N, 2, base frame) at ``stamp`` seconds."""
        cfg = self.config
        if self.last_pose is None:
            return self._first(points, stamp, odom)
        if self.local_map is None or self.local_map.size < cfg.min_points:
            # Too little map to register against yet (sparse returns): the prediction moves on, so the next
            # keyframes can grow the map (a pose held still here would never make one).
            _, status, _ = self._predict(stamp, odom, count_jumps=False)
            pose = self.predict_only(stamp, odom)
            method = "odometry" if status == "used" else "predicted"
            return TrackResult(pose, self.last_match_covariance, 0.0, method, status)
        predicted, odom_status, odom_turn = self._predict(stamp, odom)  # odometry, or constant velocity
        prior, match, method, pose, covariance = self._fit(points, predicted, odom_status, odom_turn, stamp)
        starts_stall = False
        if self._may_stall(stamp, odom, odom_status):
            # The reading repeats while the robot moved: it stopped (the odometry holds) or the odometry's messages
            # stopped coming (a stall: the reading says nothing). The scan tells: the constant-velocity fit must
            # beat the odometry's clearly.
            counters = (self.fallbacks, self.poor_matches, self.feature_guesses)
            moving = self._constant_velocity(stamp)
            stalled = self._fit(points, moving, "stalled", 0.0, stamp)
            if stalled[1].score >= match.score + cfg.stall_margin:  # (prior, match, method, pose, covariance)
                odom_status, starts_stall = "stalled", True
                prior, match, method, pose, covariance = stalled
            else:
                self.fallbacks, self.poor_matches, self.feature_guesses = counters
        self._learn_odometry(match, pose, method, odom_status, odom)  # a confident match calibrates the odometry
        # A pose kept far from the odometry's prediction (a confident fit) makes the next prediction suspect: the
        # next fit is not gated by it (it may be the one that comes back).
        self._off_prediction = None
        if method != "odometry" and prior is not None and not self._plausible(match, prior):
            self._off_prediction = prior.mean @ pose.inverse()
        self.last_match_covariance = covariance
        self._advance(pose, stamp, odom, starts_stall=starts_stall)
        return TrackResult(pose, covariance, match.score, method, odom_status, match)

    def _fit(self, points: FloatArray, predicted: SE2, odom_status: str, odom_turn: float,
             stamp: float) -> tuple[PosePrior | None, MatchResult, str, SE2, FloatArray]:
        """(prior, match, method, pose, covariance) of the scan from ``predicted``: the prediction as a weighted
        prior, point-to-line from the best guesses, held along a free direction, retried when poor, judged."""
        prior = self._prior(predicted, odom_status, stamp)
        match = self._match(points, predicted, prior, odom_status, stamp)
        match = self._held_along_free_direction(points, match, predicted, prior, odom_status)
        match, method = self._fallback_if_poor(points, match, predicted, prior, odom_status, odom_turn, stamp)
        pose, covariance, method = self._judged(match, method, predicted, prior, odom_status)  # or the prediction
        return prior, match, method, pose, covariance

    def _prior(self, predicted: SE2, odom_status: str, stamp: float) -> PosePrior | None:
        """The prediction as a prior on the registration: the plausible odometry weighed by the calibrated motion
        model; without odometry (and after an odometry jump), loosely, the constant-velocity guess."""
        assert self.last_pose is not None
        cfg = self.config
        if odom_status == "used":
            sxy, sth = self._odometry_sigmas(self._odometry_base()[0].between(predicted))
            return PosePrior(predicted, prior_information(predicted, sxy, sth))
        if odom_status in _MOTION_PRIOR and self.last_stamp is not None and stamp > self.last_stamp:
            # No odometry: the constant-velocity guess, loosely, holds directions the map leaves free.
            moving = predicted if odom_status != "jump" else self._constant_velocity(stamp)
            info = prior_information(moving, cfg.motion_sigma_xy_m, cfg.motion_sigma_theta_rad)
            return PosePrior(moving, info)
        return None

    def _match(self, points: FloatArray, predicted: SE2, prior: PosePrior | None, odom_status: str,
               stamp: float) -> MatchResult:
        """The registration from the prediction (or the feature matcher's guess), from the correlative search's
        guess after a long step, restarted from its optimum; after an odometry jump also from the constant
        velocity and from half the odometry's step. The best fit is kept."""
        assert self.last_pose is not None
        cfg = self.config
        start = self._feature_guess(points, predicted) if cfg.feature_initial else predicted
        match = self._register(points, start, prior)
        step = self.last_pose.between(predicted)
        if cfg.correlative_guess and (
            step.translation_norm >= cfg.correlative_min_step_m or abs(step.theta) >= cfg.correlative_min_step_rad
        ):
            # A long step: ICP started from the prediction stops in the local minimum nearest to it (it
            # inherits the odometry's error); started from the correlative search's best pose over the motion
            # model's window it need not. The better fit of the two is kept.
            guess = self._correlative_guess(points, predicted, step)
            if guess is not None:
                second = self._register(points, guess, prior)
                if second.score > match.score and self._not_less_plausible(second, match, prior, stamp):
                    match = second
        for _ in range(cfg.restarts):
            # Restarted from its own optimum with the full gate: a registration that stopped short of the
            # optimum (the gate shrank around the guess) moves on; one that converged stays.
            match = self._register(points, match.T_ref_cur, prior)
        if odom_status == "jump":
            # Implausible odometry: also try the constant-velocity guess and half the odometry's step.
            for guess in (self._constant_velocity(stamp), self.last_pose @ _half(self.last_pose.between(predicted))):
                second = self._register(points, guess, prior)
                if second.score > match.score:
                    match = second
        return match

    def _held_along_free_direction(self, points: FloatArray, match: MatchResult, predicted: SE2,
                                   prior: PosePrior | None, odom_status: str) -> MatchResult:
        """Without odometry, a fit the scan leaves free along a direction (a corridor) registered again from the
        constant-velocity prediction with the prior tight along that direction (``motion_hold_sigma_m``): the
        loose prior lets the registration slide there (mit-csail with its ranges cut to 8 m stopped in a corridor
        while the robot walked on, and its relations error went from 2.6 to 14 cm). The held fit is kept unless it
        fits clearly worse."""
        cfg = self.config
        if odom_status not in _MOTION_PRIOR or prior is None or not match.degenerate or cfg.motion_hold_sigma_m <= 0.0:
            return match
        d = np.asarray(match.details.get("weak_direction", (1.0, 0.0)), dtype=np.float64)
        information = prior.information.copy()
        along = float(d @ information[:2, :2] @ d)  # the loose prior's information along it
        information[:2, :2] += max(1.0 / cfg.motion_hold_sigma_m**2 - along, 0.0) * np.outer(d, d)
        held = self._register(points, predicted, PosePrior(prior.mean, information))
        return held if held.score >= match.score - _HOLD_SCORE_MARGIN else match

    def _fallback_if_poor(self, points: FloatArray, match: MatchResult, predicted: SE2, prior: PosePrior | None,
                          odom_status: str, odom_turn: float, stamp: float) -> tuple[MatchResult, str]:
        """A poor fit (too few inliers) retried by the correlative search over a wider window around the
        prediction; (the match kept, "map" or "fallback")."""
        cfg = self.config
        if match.score >= cfg.min_inlier_fraction:
            return match, "map"
        window_rad = cfg.fallback_window_rad + (abs(odom_turn) if odom_status == "jump" else 0.0)
        if odom_status in _NO_ODOMETRY and self.last_stamp is not None:
            # Without odometry the constant-velocity guess knows nothing of a turn that reversed: the scan may have
            # turned by as much as the fastest plausible turn over its gap (mit-csail every third scan, lidar only:
            # a 64 deg reversal in 0.64 s outside the window tore the map's end, ATE 3.10 -> 0.23 m).
            window_rad += cfg.odom_max_turn_rate_rps * max(stamp - self.last_stamp, 0.0)
        retry = self._fallback(points, predicted, window_rad, prior)
        # A wide search finds some fit anywhere: it must beat the local one clearly.
        if (
            retry is not None and retry.score > match.score + cfg.fallback_margin
            and self._not_less_plausible(retry, match, prior, stamp)
        ):
            self.fallbacks += 1
            return retry, "fallback"
        return match, "map"

    def _judged(self, match: MatchResult, method: str, predicted: SE2, prior: PosePrior | None,
                odom_status: str) -> tuple[SE2, FloatArray, str]:
        """(pose, covariance, method): the match's, or the prediction's where nothing fits (or a poor fit lies far
        beyond what the calibrated odometry allows)."""
        assert self.last_pose is not None
        cfg = self.config
        pose = match.T_ref_cur
        covariance = match.covariance
        poor = match.score < cfg.min_inlier_fraction
        self.poor_matches += int(poor)
        if odom_status == "used" and poor and (
            match.score < cfg.odometry_fallback_score or not self._plausible(match, prior)
        ):
            # Nothing fits, or a poor fit lies far beyond what the calibrated odometry allows: the odometry is
            # the better estimate.
            pose, method = predicted, "odometry"
            sxy, sth = self._odometry_sigmas(self._odometry_base()[0].between(predicted))
            covariance = np.diag([sxy**2, sxy**2, sth**2])
        elif odom_status != "used" and match.score < cfg.odometry_fallback_score:
            # Nothing fits and no odometry: the motion model's guess, not a fit to nothing (a YDLIDAR X4 scan of
            # 30 returns fitted nowhere set a 3 m/s velocity, and each next guess ran further away).
            pose, method = predicted, "predicted"
            covariance = np.diag([cfg.motion_sigma_xy_m**2, cfg.motion_sigma_xy_m**2, cfg.motion_sigma_theta_rad**2])
        return pose, covariance, method

    def _learn_odometry(self, match: MatchResult, pose: SE2, method: str, odom_status: str,
                        odom: SE2 | None) -> None:
        """A confident match tells how far this log's odometry can be trusted: the scan's own pose, without the
        prior's pull (judged against the fused pose, a tight prior would confirm itself); any other scan breaks
        the calibration's chain of steps."""
        cfg = self.config
        if (
            self.motion_model is not None and odom_status == "used" and method == "map"
            and match.score >= cfg.min_inlier_fraction and not match.degenerate
        ):
            scan_only = match.details.get("T_scan_only", pose)
            assert isinstance(scan_only, SE2) and odom is not None and self.last_odom is not None
            self.calibration.observe(
                self.motion_model, self.last_odom.between(odom), self._odometry_base()[0].between(scan_only)
            )
        else:
            self.calibration.break_chain()

    def _first(self, points: FloatArray, stamp: float, odom: SE2 | None) -> TrackResult:
        """The first scan: at the origin, or at ``start_pose`` refined against the local map when it fits there."""
        pose, covariance, score, match = SE2.identity(), np.diag([1e-4, 1e-4, 1e-6]), 1.0, None
        if self.start_pose is not None:
            pose = self.start_pose
            if self.local_map is not None and self.local_map.size >= self.config.min_points:
                fitted = self._register(points, pose, None)
                if fitted.score >= self.config.min_inlier_fraction and not fitted.degenerate:
                    pose, covariance, score, match = fitted.T_ref_cur, fitted.covariance, fitted.score, fitted
        self.last_match_covariance = covariance
        self._advance(pose, stamp, odom)
        return TrackResult(pose, covariance, score, "first", "absent", match)

    def _plausible(self, match: MatchResult, prior: PosePrior | None) -> bool:
        """Whether ``match`` lies within ``prior_gate`` sigmas (Mahalanobis) of the prior's mean.

        Only once the odometry is calibrated: before that the prior's sigmas are the nominal model's, not what
        this log's odometry has shown. After a pose kept beyond the gate the prediction starts from that pose, so
        the fit that comes back would read as implausible (csail (b): a confident turn-in-place fit 9.8 deg off
        correct odometry at scan 42, the next scan's fit back refused, the 9 deg kept in the map): a confident fit
        is then not gated, and a poor one is gated about the odometry laid from where the pose before was
        predicted. A poor fit that moves on away is refused (fhw (b) seed 1, a turn in place: scans 57-59 of 35-46 %
        inliers took 9.1, 7.3 and 6.6 deg steps off correct odometry, each ungated by the one before)."""
        gate = self.config.prior_gate
        if prior is None or gate <= 0.0 or not self.calibration.fitted:
            return True
        mean = prior.mean
        if self._off_prediction is not None:
            if match.score >= self.config.min_inlier_fraction:
                return True
            mean = self._off_prediction @ mean
        e = match.T_ref_cur.as_vector() - mean.as_vector()  # the registration's parametrisation
        e[2] = (e[2] + math.pi) % (2.0 * math.pi) - math.pi
        return float(e @ prior.information @ e) <= gate * gate

    def _not_less_plausible(self, candidate: MatchResult, current: MatchResult, prior: PosePrior | None,
                            stamp: float) -> bool:
        """A candidate beyond the gate may replace only a fit beyond it too (a wider search finds fits anywhere), or a
        poor fit it outscores twice over while it keeps the tracked motion going better than that fit does: then the
        odometry is what is wrong (mit-csail 1731, its stream a scan late: the odometry turned -4.9 deg, a fit of 91 %
        inliers +7.2 deg 8.4 sigmas from it, the poor one of 43 % -6.6 deg within the gate, the motion +5.6 deg)."""
        if self._plausible(candidate, prior) or not self._plausible(current, prior):
            return True
        if candidate.score < max(2.0 * current.score, self.config.min_inlier_fraction):
            return False
        moving = self._constant_velocity(stamp)
        return _off(moving, candidate.T_ref_cur) < _off(moving, current.T_ref_cur)

    def _odometry_sigmas(self, step: SE2) -> tuple[float, float]:
        """The odometry prior's (sigma_xy_m, sigma_theta_rad): the calibrated motion model's, at least the floor;
        the heading's widened until the calibration has its first fit (``uncalibrated_theta_scale``)."""
        sxy, sth = self.calibration.sigmas(self.motion_model, step) if self.motion_model is not None else (0.0, 0.0)
        if not self.calibration.fitted:
            sth *= self.config.uncalibrated_theta_scale
        return max(sxy, self.config.odom_sigma_xy_m), max(sth, self.config.odom_sigma_theta_rad)

    def _correlative_guess(self, points: FloatArray, predicted: SE2, step: SE2) -> SE2 | None:
        """The correlative search's best pose within 3 sigma of the motion model around ``predicted``."""
        cfg = self.config
        sxy, sth = self._odometry_sigmas(step)
        pose, score = self._correlative().best_pose(
            points, predicted, window_xy_m=min(3.0 * sxy, cfg.fallback_window_m),
            window_theta_rad=min(3.0 * sth, cfg.fallback_window_rad),
        )
        return pose if score >= 0.2 else None

    def _correlative(self) -> CorrelativeMatcher:
        assert self.local_map is not None
        cfg = self.config
        if self._grid is None:
            # The project's correlative matcher (Olson's multi-level branch and bound) on the local map.
            csm = CorrelativeConfig(
                resolution_m=cfg.fallback_resolution_m,
                sigma_m=cfg.fallback_resolution_m,
                max_angular_step_rad=math.radians(1.0),
                refine_iterations=0,
            )
            self._grid = CorrelativeMatcher(self.local_map.points, csm, ordered=False)
        return self._grid

    def _feature_guess(self, points: FloatArray, predicted: SE2) -> SE2:
        """The feature matcher's pose of ``points`` against the local map's features, else the prediction."""
        lf = self.local_features
        if lf is None or lf.line_count < 3:
            return predicted
        try:
            found = match_features(lf, extract_scan_features(points), predicted)
        except LidarSlamError:
            return predicted
        if not found.converged or found.degenerate or predicted.between(found.T_ref_cur).translation_norm > 0.5:
            return predicted
        self.feature_guesses += 1
        return found.T_ref_cur

    def _constant_velocity(self, stamp: float) -> SE2:
        assert self.last_pose is not None
        dt = stamp - self.last_stamp if self.last_stamp is not None else 0.0
        return self.last_pose @ SE2.from_vector(self.velocity * dt) if dt > 0 else self.last_pose

    def _register(self, points: FloatArray, initial: SE2, prior: PosePrior | None) -> MatchResult:
        assert self.local_map is not None
        cfg = self.config
        return register_points(
            self.local_map,
            points,
            initial,
            prior=prior,
            max_correspondence_m=cfg.max_correspondence_m,
            min_correspondence_m=cfg.min_correspondence_m,
            iterations=cfg.icp_iterations,
            tolerance=cfg.icp_tolerance,
            requery_m=cfg.requery_m,
            requery_rad=cfg.requery_rad,
            point_sigma_m=cfg.point_sigma_m,
            prior_huber_k=cfg.prior_huber_k,
        )

    def _fallback(
        self, points: FloatArray, predicted: SE2, window_rad: float, prior: PosePrior | None
    ) -> MatchResult | None:
        """Correlative search around the prediction, then point-to-line refinement (with the same prior)."""
        cfg = self.config
        found = self._correlative().match(
            points, predicted, window_xy_m=cfg.fallback_window_m, window_theta_rad=min(window_rad, math.pi)
        )
        if found.score < 0.2:
            return None
        return self._register(points, found.T_ref_cur, prior)

    def _advance(self, pose: SE2, stamp: float, odom: SE2 | None, *, starts_stall: bool = False) -> None:
        """Move on to ``pose``. The velocity is the step's, within the fastest plausible motion
        (``odom_max_speed_mps``, ``odom_max_turn_rate_rps``): a step over a short stamp gap would otherwise
        extrapolate to tens of metres a second."""
        if starts_stall:
            assert self.last_pose is not None and self.last_stamp is not None
            self._stall = (self.last_pose, self.last_stamp)
        elif odom is None or self.last_odom is None or not self._stalled(odom):
            self._stall = None
        self.odometry_stalled_scans += int(self._stall is not None)
        if self.last_pose is not None and self.last_stamp is not None and stamp > self.last_stamp:
            self.velocity = self._plausible_velocity(self.last_pose.between(pose), stamp - self.last_stamp)
        if odom is None:
            self.corrected_odom = None
        elif self.last_odom is None or self.corrected_odom is None:
            self.corrected_odom = odom
        else:
            self.corrected_odom = self.corrected_odom @ self.calibration.correct(self.last_odom.between(odom))
        self.last_pose = pose
        self.last_stamp = stamp
        self.last_odom = odom

    def _plausible_velocity(self, step: SE2, dt: float) -> FloatArray:
        """(vx, vy, omega) of ``step`` taken in ``dt`` seconds, within ``odom_max_speed_mps`` and
        ``odom_max_turn_rate_rps``."""
        cfg = self.config
        v = step.as_vector() / dt
        speed = math.hypot(v[0], v[1])
        if speed > cfg.odom_max_speed_mps:
            v[:2] *= cfg.odom_max_speed_mps / speed
        v[2] = float(np.clip(v[2], -cfg.odom_max_turn_rate_rps, cfg.odom_max_turn_rate_rps))
        return v


_NO_ODOMETRY = ("absent", "stalled")  # odometry statuses under which the constant-velocity prediction serves
_MOTION_PRIOR = (*_NO_ODOMETRY, "jump")  # statuses whose prior is the constant velocity (a jump's step: a guess only)
_UNCHANGED = 1e-9  # a reading "repeats" the last within this (metres, radians: arithmetic noise of between())
_MOVING_M = 0.05  # tracked motion over a scan's gap from which a repeated reading is a stall, not a robot at rest
_MOVING_RAD = math.radians(2.0)


def extract_scan_features(points: FloatArray) -> FeatureSet:
    """Lines and corners of (M, 2) points in beam order, sensor at the origin; empty when there are none."""
    try:
        return extract_features(points)
    except LidarSlamError:
        return FeatureSet()


def _off(expected: SE2, pose: SE2) -> float:
    """How far ``pose`` lies from ``expected``: metres, a radian counting as half a metre."""
    e = expected.between(pose)
    return e.translation_norm + 0.5 * abs(e.theta)


def _half(step: SE2) -> SE2:
    return SE2(0.5 * step.x, 0.5 * step.y, 0.5 * step.theta)

