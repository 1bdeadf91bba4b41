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

from dataclasses import dataclass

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
        d = step.translation_norm
        sigma_xy = self.base_xy_m + self.xy_per_m * d
        sigma_theta = self.base_theta_rad + self.theta_per_m * d + self.theta_per_rad * abs(step.theta)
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
class OdometryCalibration:
    """How far a log's odometry strays from the scans, learnt as the run goes by.

    Each confidently matched step gives the odometry's error against the match, in units of the motion
    model's sigmas; their spread over the last ``window`` steps, per translation and heading, scales the model. A log whose odometry is the corrected trajectory keeps
    a scale near the matcher's own noise; odometry that slips or lags the scans is trusted less.
    """

    window: int = 100
    min_samples: int = 10
    min_scale: float = 1.0
    max_scale: float = 30.0
    z_xy: list[float] | None = None
    z_theta: list[float] | None = None

    def observe(self, model: MotionModel, odometry_step: SE2, matched_step: SE2) -> None:
        """Record one step: the odometry's relative pose and the scan match's, same start frame."""
        if self.z_xy is None or self.z_theta is None:
            self.z_xy, self.z_theta = [], []
        sxy, sth = model.sigmas(odometry_step)
        e = odometry_step.inverse() @ matched_step
        self.z_xy.append(float(np.hypot(e.x, e.y)) / (sxy * 2.146))  # a 2D Gaussian radius: 90 % within 2.146 sigma
        self.z_theta.append(abs(e.theta) / (sth * 1.645))
        del self.z_xy[: -self.window], self.z_theta[: -self.window]

    def scales(self) -> tuple[float, float]:
        """(translation, heading) factors on the model's sigmas; 1 until ``min_samples`` steps were seen."""
        if not self.z_xy or not self.z_theta or len(self.z_xy) < self.min_samples:
            return 1.0, 1.0
        clip = lambda v: float(min(max(v, self.min_scale), self.max_scale))  # noqa: E731
        return clip(float(np.percentile(self.z_xy, 90))), clip(float(np.percentile(self.z_theta, 90)))

    def sigmas(self, model: MotionModel, step: SE2) -> tuple[float, float]:
        """The model's sigmas of ``step`` scaled by what the log's odometry has shown so far."""
        sxy, sth = model.sigmas(step)
        kxy, kth = self.scales()
        return sxy * kxy, sth * kth
