"""The odometry motion model: how far an odometry step can be trusted, as a function of the step.

Wheel odometry errs in proportion to what the wheels did (Thrun, Burgard & Fox, *Probabilistic Robotics*,
ch. 5.4: the odometry motion model's alpha parameters): translation error grows with the distance,
heading error with the distance and with the turn. A step of the log becomes a Gaussian on the relative
pose whose standard deviations are

    sigma_xy    = base_xy + xy_per_m · d
    sigma_theta = base_theta + theta_per_m · d + theta_per_rad · |dtheta|

with d the step's translation. The same model weighs the odometry as the front end's prior and as the
pose graph's odometry edges between keyframes, so a long step counts less than a short one instead of
being discarded past a fixed size.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.geometry import SE2

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class MotionModel:
    """Standard deviations of an odometry step (see the module docstring); metres and radians."""

    base_xy_m: float
    xy_per_m: float
    base_theta_rad: float
    theta_per_m: float
    theta_per_rad: float

    def sigmas(self, step: SE2) -> tuple[float, float]:
        """(sigma_xy_m, sigma_theta_rad) of the relative pose ``step``."""
        return self.sigmas_for(step.translation_norm, abs(step.theta))

    def sigmas_for(self, distance: Any, turn: Any) -> tuple[Any, Any]:
        """:meth:`sigmas` of steps of that length (m) and absolute turn (rad): floats, or arrays of them."""
        sigma_xy = self.base_xy_m + self.xy_per_m * distance
        sigma_theta = self.base_theta_rad + self.theta_per_m * distance + self.theta_per_rad * turn
        return sigma_xy, sigma_theta

    def covariance(self, step: SE2) -> FloatArray:
        """(3, 3) covariance of (x, y, theta) of ``step``, in the frame the step starts from."""
        sxy, sth = self.sigmas(step)
        return np.diag([sxy**2, sxy**2, sth**2])

    def information(self, step: SE2) -> FloatArray:
        """(3, 3) information of ``step`` (the inverse of :meth:`covariance`)."""
        sxy, sth = self.sigmas(step)
        return np.diag([1.0 / sxy**2, 1.0 / sxy**2, 1.0 / sth**2])


@dataclass
class SigmaScale:
    """How far the odometry strays from confident scan matches, in units of the motion model's sigmas.

    Each observed step adds its translation and heading error over the model's sigma of that step; the 90th
    percentile of the last ``window`` steps (over a Gaussian's own: 2.146 for a 2D radius, 1.645 for an
    angle) scales the model, clipped to [1, max_scale]; below 1 (down to min_scale) only when the steps of at
    least ``long_step_m`` of motion say so, as a short step's error is mostly the match's own. Until the
    window holds ``min_samples`` steps and ``min_travel_m`` of motion (a radian counting as
    ``metres_per_rad``) the scale is 1: a robot standing still shows nothing of its odometry's errors.
    """

    min_scale: float = 1.0
    max_scale: float = 30.0
    window: int = 100
    min_samples: int = 10
    min_travel_m: float = 5.0
    metres_per_rad: float = 0.5
    long_step_m: float = 0.3
    z_xy: list[float] = field(default_factory=list)
    z_theta: list[float] = field(default_factory=list)
    z_motion: list[float] = field(default_factory=list)
    _scales: tuple[float, float] | None = None  # scales() since the last observe()

    def observe(self, model: MotionModel, odometry_step: SE2, matched_step: SE2) -> None:
        """Record one step: the odometry's relative pose (corrected as known) and the match's, same start frame."""
        sxy, sth = model.sigmas(odometry_step)
        e = odometry_step.inverse() @ matched_step
        self.z_xy.append(float(np.hypot(e.x, e.y)) / (sxy * 2.146))
        self.z_theta.append(abs(e.theta) / (sth * 1.645))
        self.z_motion.append(odometry_step.translation_norm + self.metres_per_rad * abs(odometry_step.theta))
        del self.z_xy[: -self.window], self.z_theta[: -self.window], self.z_motion[: -self.window]
        self._scales = None

    def scales(self) -> tuple[float, float]:
        """(translation, heading) factors on the model's sigmas."""
        if self._scales is None:
            self._scales = self._estimate()
        return self._scales

    def _estimate(self) -> tuple[float, float]:
        if len(self.z_xy) < self.min_samples or sum(self.z_motion) < self.min_travel_m:
            return 1.0, 1.0
        z = np.array([self.z_xy, self.z_theta])
        out = np.clip(_percentile90(z), 1.0, self.max_scale)
        long = np.asarray(self.z_motion) >= self.long_step_m
        if self.min_scale < 1.0 and long.sum() >= self.min_samples:
            # Below the model only on steps long enough for the odometry's error to show past the match's own.
            better = _percentile90(z[:, long])
            out = np.where(better < 1.0, np.maximum(better, self.min_scale), out)
        return float(out[0]), float(out[1])


@dataclass
class OdometryCalibration:
    """How far a log's odometry strays from the scans, learnt as the run goes by.

    Wheel odometry errs in two ways (Borenstein & Feng 1996): systematically (a wrong wheel radius scales
    every distance; unequal wheels turn the heading in proportion to the distance; a wrong wheelbase scales
    every turn) and at random (slip). Each confidently matched step gives both. The systematic part is a
    least-squares fit over the last ``window_m`` metres of motion (a radian of turn counting as
    ``metres_per_rad``), ``matched distance = k · odometry distance`` and ``heading error = c · odometry
    distance + g · odometry turn``, trimmed of outlying steps and each term shrunk towards none by its
    standard error; it corrects every later step (:meth:`correct`). What remains, in units of the motion
    model's sigmas (:class:`SigmaScale`), scales the model: odometry that slips is trusted less.
    """

    min_samples: int = 10
    window_m: float = 30.0
    metres_per_rad: float = 0.5
    min_travel_m: float = 5.0
    significance: float = 2.5
    max_drift_rad_per_m: float = 0.1
    # How wrong wheel odometry can be: a distance scale k within [1/f, f], a turn scale 1 - g within [0, f]
    # (hokuyo-urg-mines' ticks give half the distance and half the turn its scans show; 0: turns never shown).
    max_scale_factor: float = 3.0
    max_turn_factor: float = 3.0
    # The prior's scale from 2 m of motion on: odometry far off (hokuyo-urg-mines' half distances) must lose its
    # weight before the systematic fit has its first chunks, or the first metres are mapped at its scale.
    random: SigmaScale = field(default_factory=lambda: SigmaScale(min_scale=0.1, min_travel_m=2.0))
    # (odometry distance, matched distance along it, odometry turn, heading error odometry - matched)
    steps: list[tuple[float, float, float, float]] = field(default_factory=list)
    distance_scale: float = 1.0  # k: the matched distance per odometry metre
    drift_rad_per_m: float = 0.0  # c: the odometry's heading error per metre travelled
    turn_error: float = 0.0  # g: the odometry's heading error per radian it turned
    fitted: bool = False  # the systematic errors have been fitted once (enough confident steps)

    every_step: list[tuple[float, float, float, float]] = field(default_factory=list)  # the run's, for run_fit
    chunk_m: float = 0.5
    _chunk_odometry: SE2 = field(default_factory=SE2.identity)
    _chunk_match: SE2 = field(default_factory=SE2.identity)

    def correct(self, odometry_step: SE2) -> SE2:
        """``odometry_step`` with the systematic errors learnt so far taken out."""
        return _corrected(odometry_step, self.distance_scale, self.drift_rad_per_m, self.turn_error)

    def run_fit(self) -> tuple[float, float, float]:
        """(k, c, g) fitted to every step of the run so far, not only the window (1, 0, 0 when too few)."""
        return self._fit(self.every_step) or (1.0, 0.0, 0.0)

    def correct_with_run_fit(self, odometry_step: SE2, fit: tuple[float, float, float]) -> SE2:
        """``odometry_step`` corrected by ``fit`` (from :meth:`run_fit`)."""
        return _corrected(odometry_step, *fit)

    def observe(self, model: MotionModel, odometry_step: SE2, matched_step: SE2) -> None:
        """Record one step: the odometry's relative pose (as logged) and the scan match's, same start frame.

        The systematic fit takes consecutive steps chained into chunks of at least ``chunk_m`` of motion: on
        short steps the odometry's own jitter (centimetres, in any direction) would count as distance the scans
        do not confirm and bias the distance scale low (errors in the variable). :meth:`break_chain` ends a chunk
        where a step was not observed.
        """
        self._chunk_odometry = self._chunk_odometry @ odometry_step
        self._chunk_match = self._chunk_match @ matched_step
        chunk = self._chunk_odometry
        if chunk.translation_norm + self.metres_per_rad * abs(chunk.theta) >= self.chunk_m:
            self._add_chunk(chunk, self._chunk_match)
            self.break_chain()
        self.random.observe(model, self.correct(odometry_step), matched_step)

    def _add_chunk(self, odometry_step: SE2, matched_step: SE2) -> None:
        d = odometry_step.translation_norm
        gap = odometry_step.theta - matched_step.theta
        e_theta = float(np.arctan2(np.sin(gap), np.cos(gap)))
        # The matched step along the odometry's direction (its norm would grow with the match's noise).
        along = (matched_step.x * odometry_step.x + matched_step.y * odometry_step.y) / d if d > 0.0 else 0.0
        self.steps.append((d, along, odometry_step.theta, e_theta))
        self.every_step.append(self.steps[-1])
        motion = np.cumsum([s[0] + self.metres_per_rad * abs(s[2]) for s in reversed(self.steps)])
        keep = min(len(self.steps), int(np.searchsorted(motion, self.window_m)) + 1)  # the last window_m metres
        del self.steps[: len(self.steps) - keep]
        self._fit_systematic()

    def break_chain(self) -> None:
        """Start a new chunk of steps (the next observed step does not follow the last one)."""
        self._chunk_odometry = SE2.identity()
        self._chunk_match = SE2.identity()

    def _fit_systematic(self) -> None:
        fit = self._fit(self.steps)
        if fit is not None:
            self.distance_scale, self.drift_rad_per_m, self.turn_error = fit
            self.fitted = True

    def _fit(self, steps: list[tuple[float, float, float, float]]) -> tuple[float, float, float] | None:
        if len(steps) < self.min_samples:
            return None
        d, along, turn, e = np.array(steps).T
        if d.sum() + self.metres_per_rad * np.abs(turn).sum() < self.min_travel_m:
            return None
        f = self.max_scale_factor
        (k,) = _shrunk_fit(d[:, None], along, np.array([1.0]), self.significance, np.array([1.0 / f]), np.array([f]))
        c_max = self.max_drift_rad_per_m
        c, g = _shrunk_fit(np.column_stack([d, turn]), e, np.zeros(2), self.significance,
                           np.array([-c_max, 1.0 - self.max_turn_factor]), np.array([c_max, 1.0]))  # fmt: skip
        return float(k), float(c), float(g)

    def scales(self) -> tuple[float, float]:
        """(translation, heading) factors on the model's sigmas (:class:`SigmaScale`)."""
        return self.random.scales()

    def sigmas(self, model: MotionModel, step: SE2) -> tuple[float, float]:
        """The model's sigmas of ``step`` scaled by what the log's odometry has shown so far."""
        sxy, sth = model.sigmas(step)
        kxy, kth = self.scales()
        return sxy * kxy, sth * kth


def _percentile90(z: FloatArray) -> FloatArray:
    """Each row's 90th percentile, equal to ``np.percentile(z, 90, axis=1)`` (linear) at a tenth of its cost."""
    n = z.shape[1]
    v = 0.9 * (n - 1)
    lo = math.floor(v)
    t = v - lo
    hi = min(lo + 1, n - 1)
    part = np.partition(z, (lo, hi), axis=1)
    a, b = part[:, lo], part[:, hi]
    d = b - a
    return a + d * t if t < 0.5 else b - d * (1.0 - t)  # numpy's lerp, exact either side


def _corrected(step: SE2, k: float, c: float, g: float) -> SE2:
    """``step`` scaled by k in distance, its heading less c per metre and g per radian turned."""
    if k == 1.0 and c == 0.0 and g == 0.0:
        return step
    return SE2(step.x * k, step.y * k, step.theta - c * step.translation_norm - g * step.theta)


def _shrunk_fit(
    X: FloatArray, y: FloatArray, none: FloatArray, significance: float, lo: FloatArray, hi: FloatArray
) -> FloatArray:
    """Coefficients ``b`` of ``y = X b`` (least squares, rows beyond 3 robust sigmas dropped), each shrunk
    towards ``none``: ``none`` within ``significance`` standard errors of it, nearly ``b`` far beyond (a
    hard threshold would switch a correction on and off as the window moves); within [``lo``, ``hi``]."""
    keep = np.ones(y.size, dtype=bool)
    for _ in range(3):
        Xk, yk = X[keep], y[keep]
        normal = Xk.T @ Xk
        if yk.size <= X.shape[1] + 1 or np.linalg.cond(normal) > 1e12:
            return none
        b = np.linalg.solve(normal, Xk.T @ yk)
        r = y - X @ b
        mad = 1.4826 * float(np.median(np.abs(r[keep]))) + 1e-9
        keep = np.abs(r) <= 3.0 * mad
    r = (y - X @ b)[keep]
    Xk = X[keep]
    if r.size <= X.shape[1] + 1:
        return none
    cov = np.linalg.inv(Xk.T @ Xk) * float(r @ r) / (r.size - X.shape[1])
    stderr = np.sqrt(np.diag(cov))
    offset = b - none
    with np.errstate(divide="ignore", invalid="ignore"):
        shrink = np.where(offset != 0.0, np.maximum(0.0, 1.0 - (significance * stderr / np.abs(offset)) ** 2), 0.0)
    return np.clip(none + shrink * offset, lo, hi)


@dataclass(frozen=True)
class ClosedLoop:
    """One closed loop seen by the odometry: its steps from the loop's first keyframe to its last, and what the
    closure measured between those two keyframes (relative pose and covariance, in the last one's frame).
    A step with a covariance of its own is not the odometry's (a gap in it, bridged by the scans): it counts
    with that covariance, unscaled."""

    steps: list[tuple[SE2, FloatArray | None]]
    measured: SE2
    covariance: FloatArray


def loop_scales(loops: list[ClosedLoop], model: MotionModel,
                min_loops: int = 5) -> tuple[float | None, float | None] | None:  # fmt: skip
    """(translation, heading) factors on ``model``'s sigmas that make the odometry's misclosure over the loops
    as large as the scaled model predicts, or None with fewer than ``min_loops`` loops. A factor is None where
    the loops do not tell it: the misclosure is explained without that noise (over a loop, a heading error
    moves the position far more than a slip of the wheels does).

    A loop's misclosure (the odometry chained from its first keyframe to its last, against the closure) is
    what the odometry got wrong over the loop, whatever the scans did: odometry far better than the scans
    (a calibrated robot, or SLAM-corrected poses) shows it here, where step-by-step comparisons with the
    matches only see the matches' own noise. The chain's covariance is propagated to first order, the
    translation and heading parts apart (it is linear in each); the factors make the median Mahalanobis
    misclosure that of a Gaussian (heading first, 1 dof; then the whole pose, 3 dof). Medians: a false
    closure among the loops does not move them.
    """
    parts = [_chain(loop, model) for loop in loops]
    if len(parts) < min_loops:
        return None
    e = np.array([p[0] for p in parts])  # (L, 3) misclosures
    c_xy, c_th, c_loop = (np.array([p[i] for p in parts]) for i in (1, 2, 3))  # (L, 3, 3) each

    def heading(k: float) -> float:
        return float(np.median(e[:, 2] ** 2 / (k**2 * c_th[:, 2, 2] + c_loop[:, 2, 2])))

    s_th = _scale_for(heading, _CHI2_MEDIAN_1)
    k_th = s_th if s_th is not None else _SCALE_RANGE[0]

    def whole(k: float) -> float:
        cov = k**2 * c_xy + k_th**2 * c_th + c_loop
        return float(np.median(np.einsum("li,li->l", e, np.linalg.solve(cov, e[:, :, None])[:, :, 0])))

    return _scale_for(whole, _CHI2_MEDIAN_3), s_th


_SCALE_RANGE = (0.01, 100.0)


def _scale_for(median_chi2: Callable[[float], float], target: float) -> float | None:
    """The factor in _SCALE_RANGE at which the decreasing ``median_chi2`` reaches ``target`` (bisection in log);
    None when it is below the target even at the smallest factor (the noise is not needed to explain it)."""
    lo, hi = _SCALE_RANGE
    if median_chi2(lo) <= target:
        return None
    if median_chi2(hi) >= target:
        return hi
    a, b = math.log(lo), math.log(hi)
    for _ in range(30):
        m = 0.5 * (a + b)
        a, b = (m, b) if median_chi2(math.exp(m)) > target else (a, m)
    return math.exp(0.5 * (a + b))


_CHI2_MEDIAN_1 = 0.4549  # the median of a chi-square with 1 and 3 degrees of freedom
_CHI2_MEDIAN_3 = 2.3660


def _chain(loop: ClosedLoop, model: MotionModel) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(misclosure (3,), translation-noise covariance, heading-noise covariance, the closure's and the bridged
    steps' covariance), all in the loop's last keyframe frame (right perturbations: T_true = T · Exp(delta)).

    Step m's noise reaches the end as Ad(P_L)^-1 Ad(P_m) (P_m: the chain's first m steps composed), so the
    chain's covariance is Ad(P_L)^-1 [sum_m Ad(P_m) Q_m Ad(P_m)^T] Ad(P_L)^-T: one pass of array maths.
    """
    xyt = np.array([(s.x, s.y, s.theta) for s, _ in loop.steps], dtype=np.float64).reshape(-1, 3)
    own = np.array([c is not None for _, c in loop.steps], dtype=bool)
    heading = np.cumsum(xyt[:, 2])
    before = np.concatenate([[0.0], heading[:-1]])  # the heading each step starts from
    c, s = np.cos(before), np.sin(before)
    x = np.cumsum(c * xyt[:, 0] - s * xyt[:, 1])
    y = np.cumsum(s * xyt[:, 0] + c * xyt[:, 1])
    ad = np.zeros((xyt.shape[0], 3, 3))  # Ad(P_m) of each prefix P_m (the chain after step m)
    cm, sm = np.cos(heading), np.sin(heading)
    ad[:, 0, 0], ad[:, 0, 1], ad[:, 0, 2] = cm, -sm, y
    ad[:, 1, 0], ad[:, 1, 1], ad[:, 1, 2] = sm, cm, -x
    ad[:, 2, 2] = 1.0
    sxy, sth = model.sigmas_for(np.hypot(xyt[:, 0], xyt[:, 1]), np.abs(xyt[:, 2]))
    sxy, sth = np.where(own, 0.0, sxy), np.where(own, 0.0, sth)  # a bridged step has its own covariance
    q_xy = np.einsum("mij,m,mkj->ik", ad[:, :, :2], sxy**2, ad[:, :, :2])
    q_th = np.einsum("mi,m,mk->ik", ad[:, :, 2], sth**2, ad[:, :, 2])
    q_own = np.zeros((3, 3))
    for m in np.flatnonzero(own):
        q_own += ad[m] @ np.asarray(loop.steps[m][1]) @ ad[m].T
    end_inv = np.linalg.inv(ad[-1])
    def to_end(q: FloatArray) -> FloatArray:
        return np.asarray(end_inv @ q @ end_inv.T, dtype=np.float64)
    e = SE2(float(x[-1]), float(y[-1]), float(heading[-1])).between(loop.measured)
    closure = np.asarray(loop.covariance, dtype=np.float64)
    return np.array([e.x, e.y, e.theta]), to_end(q_xy), to_end(q_th), closure + to_end(q_own)
