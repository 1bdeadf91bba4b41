"""Wheel-odometry errors laid over a log's odometry, so corrected or clean logs behave like a real robot.

The model corrupts each logged increment ``T_prev_cur`` (robot frame) the way uncalibrated wheel odometry
does (Borenstein & Feng 1996 split its errors into systematic and non-systematic ones):

- systematic: a translation scale error (a wrong wheel radius) and a heading drift proportional to the
  distance travelled (unequal wheel radii, a wrong wheelbase);
- non-systematic: white noise on x, y and heading at every step (slip, uneven floor).

The corrupted increments are chained from the first scan's odometry, so the error accumulates as it does
in dead reckoning.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from lidarslam.errors import ScanError
from lidarslam.geometry import SE2
from lidarslam.types import LaserScan


def degrade_odometry(
    scans: list[LaserScan],
    *,
    seed: int,
    scale: float = 0.03,
    drift_deg_per_m: float = 1.5,
    sigma_xy_m: float = 0.02,
    sigma_theta_deg: float = 0.5,
) -> list[LaserScan]:
    """The scans with their ``odom`` replaced by a degraded dead reckoning of the logged increments.

    For each increment ``step = odom[k-1].between(odom[k])`` (robot frame of scan k-1, metres / radians):
    ``SE2(x (1 + scale) + n_x, y (1 + scale) + n_y, theta + drift · |step translation| + n_theta)`` with
    ``n_x, n_y ~ N(0, sigma_xy_m²)`` and ``n_theta ~ N(0, sigma_theta_deg²)``, drawn from
    ``numpy.random.default_rng(seed)`` (the same seed gives the same odometry). The first scan keeps its
    odometry; everything but ``odom`` is kept. Raises :class:`ScanError` naming the first scan without
    odometry: there is nothing to degrade, and a silent copy would pass for degraded odometry.
    """
    missing = next((k for k, s in enumerate(scans) if s.odom is None), None)
    if missing is not None:
        raise ScanError(f"degrade_odometry: scan {missing} of {len(scans)} has no odometry")
    if not scans:
        return []
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((len(scans) - 1, 3)) * np.array([sigma_xy_m, sigma_xy_m, math.radians(sigma_theta_deg)])
    drift_rad_per_m = math.radians(drift_deg_per_m)
    logged = [s.odom for s in scans if s.odom is not None]
    T_odom_cur = logged[0]
    out = [scans[0]]
    for k in range(1, len(scans)):
        step = logged[k - 1].between(logged[k])
        n_x, n_y, n_theta = noise[k - 1]
        degraded = SE2(
            step.x * (1.0 + scale) + n_x,
            step.y * (1.0 + scale) + n_y,
            step.theta + drift_rad_per_m * step.translation_norm + n_theta,
        )
        T_odom_cur = T_odom_cur @ degraded
        out.append(replace(scans[k], odom=T_odom_cur))
    return out
