"""Interlaced sweeps: the odd beams of a scan are taken a little later than the even ones.

A SICK LMS at 0.5° resolution builds its 361 beams from two 1° sweeps of its rotating mirror, one
sweep (13.3 ms at 75 Hz) apart, shifted by half a degree. While the robot moves, the two halves see
the world from poses ``v · delay`` apart: on mit-csail the odd beams registered to the even beams of
the same scan sit 1.3 cm ahead at 1 m/s and 0.76° round at 1 rad/s, a zig-zag that spoils every
normal and every match during fast turns. The delay is not in the log, so :class:`InterlaceCalibration`
measures it on the run's own scans: the odd half registered to the even half of a moving scan gives a
shift, the tracked velocity times the delay predicts it, and the least-squares delay over the first
moving scans is kept when it is clearly non-zero (a sensor without interlaced sweeps measures ~0 and
its scans are left as they are). :func:`deskew_interlaced` then moves both halves to the scan's mid
time (``delay / 2`` after the even sweep) by the constant-velocity motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lidarslam.geometry import SE2
from lidarslam.slam2d.config import FrontEndConfig
from lidarslam.slam2d.localmap import PointMap, estimate_normals, register_points
from lidarslam.types import LaserScan

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def beam_points(scan: LaserScan, min_range_m: float, max_range_m: float) -> tuple[FloatArray, BoolArray]:
    """Valid returns as (M, 2) base-frame points in beam order, and (M,) True where the beam index is odd."""
    ok = scan.valid_mask() & (scan.ranges >= min_range_m) & (scan.ranges <= max_range_m)
    r, a = scan.ranges[ok], scan.angles[ok]
    pts = scan.T_base_laser.apply(np.column_stack((r * np.cos(a), r * np.sin(a))))
    odd = (np.flatnonzero(ok) % 2).astype(bool)
    return pts, odd


def deskew_interlaced(points: FloatArray, odd: BoolArray, twist: FloatArray, delay_s: float) -> FloatArray:
    """Both halves of an interlaced scan moved to its mid time.

    points: (M, 2) base frame, metres; odd: (M,) the beams of the later sweep; twist: (vx, vy, omega)
    of the base in its own frame (m/s, rad/s); delay_s: the odd sweep's delay after the even one.
    A point seen ``t`` seconds after the mid time, from the pose ``exp(twist · t)``, is mapped by it.
    """
    if delay_s == 0.0 or points.shape[0] == 0:
        return points
    t = np.where(odd, 0.5 * delay_s, -0.5 * delay_s)
    dth = twist[2] * t
    c, s = np.cos(dth), np.sin(dth)
    out = np.empty_like(points)
    out[:, 0] = c * points[:, 0] - s * points[:, 1] + twist[0] * t
    out[:, 1] = s * points[:, 0] + c * points[:, 1] + twist[1] * t
    return out


@dataclass
class InterlaceCalibration:
    """Least-squares delay of the odd sweep from the first moving scans of a run (plain state, pickles).

    ``delay_s`` is None while samples are gathered, then the estimate (0.0 when not clearly non-zero).
    Shifts are compared in metres, with rotations counted at ``lever_m`` (1 m) so both weigh alike.
    """

    config: FrontEndConfig
    delay_s: float | None = None
    samples: int = 0
    sum_vv: float = 0.0
    sum_vs: float = 0.0
    sum_ss: float = 0.0
    lever_m: float = 1.0

    def __post_init__(self) -> None:
        if self.config.interlace_delay_s >= 0.0:
            self.delay_s = self.config.interlace_delay_s

    def observe(self, points: FloatArray, odd: BoolArray, twist: FloatArray) -> None:
        """One scan's raw points and its tracked twist (vx, vy, omega); ignored unless it moves enough."""
        cfg = self.config
        if self.delay_s is not None:
            return
        speed = math.hypot(float(twist[0]), float(twist[1])) + self.lever_m * abs(float(twist[2]))
        if speed < cfg.interlace_min_speed_mps or np.count_nonzero(odd) < 40 or np.count_nonzero(~odd) < 40:
            return
        even = points[~odd]
        normals, ok = estimate_normals(even, 1)
        if np.count_nonzero(ok) < 40:
            return
        match = register_points(
            PointMap(even[ok], normals[ok]),
            points[odd],
            SE2.identity(),
            max_correspondence_m=0.2,
            min_correspondence_m=0.05,
            iterations=10,
        )
        if match.score < 0.6 or match.degenerate:
            return
        shift = np.array([match.T_ref_cur.x, match.T_ref_cur.y, self.lever_m * match.T_ref_cur.theta])
        v = np.array([float(twist[0]), float(twist[1]), self.lever_m * float(twist[2])])
        self.sum_vv += float(v @ v)
        self.sum_vs += float(v @ shift)
        self.sum_ss += float(shift @ shift)
        self.samples += 1
        if self.samples >= cfg.interlace_samples:
            self.delay_s = self._estimate()

    def _estimate(self) -> float:
        """The delay when it explains the shifts clearly (4 standard errors from zero), else 0."""
        delay = self.sum_vs / self.sum_vv
        residual = max(self.sum_ss - delay * self.sum_vs, 0.0)
        dof = max(3 * self.samples - 1, 1)
        std_err = math.sqrt(residual / dof / self.sum_vv)
        return delay if abs(delay) > 4.0 * std_err else 0.0
