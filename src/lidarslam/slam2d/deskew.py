"""A scan's returns moved to one instant: the sweep of a spinning scanner, and interlaced sweeps.

A spinning scanner (a Hokuyo URG, an RPLIDAR or a YDLIDAR) takes its beams one after another over its whole
turn: 66 ms for a URG-04LX's 240°, ~140 ms for a YDLIDAR X4's 360°. A robot turning at 60°/s meanwhile turns
4-8° between the first beam and the last, so a wall seen at both ends of the sweep is drawn twice. When the
log gives the beams' timing (``LaserScan.time_increment``: ROS bags carry it, the Hokuyo ``.dat`` reader knows
its URG-04LX), :func:`deskew` moves each return to the pose at the end of the sweep by the tracked motion,
as KISS-ICP and Cartographer do with per-point times. The end, not the stamp (the first beam): the step tracked
from the previous scan to this one is the motion during this scan's sweep, while at the first beam the sweep
lies ahead, in a step not yet tracked (simulated RPLIDAR at 1 m/s and up to 80 deg/s: ATE 5.0 cm taken as
one instant, 4.0 deskewed to the first beam, 2.2 to the end, 1.8 registered again there; 1.7 without the
skew), so :func:`at_sweep_end` stamps such a scan at its end.

A SICK LMS at 0.5° resolution builds its 361 beams from two 1° sweeps of its rotating mirror, one
sweep (13.3 ms at 75 Hz) apart, shifted by half a degree. While the robot moves, the two halves see
the world from poses ``v · delay`` apart: on mit-csail the odd beams registered to the even beams of
the same scan sit 1.3 cm ahead at 1 m/s and 0.76° round at 1 rad/s, a zig-zag that spoils every
normal and every match during fast turns. The delay is not in the log, so :class:`InterlaceCalibration`
measures it on the run's own scans: the odd half registered to the even half of a moving scan gives a
shift, the tracked velocity times the delay predicts it, and the least-squares delay over the first
moving scans is kept when it is clearly non-zero (a sensor without interlaced sweeps measures ~0 and
its scans are left as they are). :func:`interlace_times` then puts both halves at the scan's mid time
(``delay / 2`` after the even sweep) for :func:`deskew`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from lidarslam.geometry import SE2
from lidarslam.slam2d.config import FrontEndConfig
from lidarslam.slam2d.localmap import PointMap, estimate_normals, register_points
from lidarslam.types import LaserScan

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def _usable(scan: LaserScan, min_range_m: float, max_range_m: float) -> BoolArray:
    return scan.valid_mask() & (scan.ranges >= min_range_m) & (scan.ranges <= max_range_m)


def beam_points(scan: LaserScan, min_range_m: float, max_range_m: float) -> tuple[FloatArray, BoolArray]:
    """Valid returns as (M, 2) base-frame points in beam order, and (M,) True where the beam index is odd."""
    ok = _usable(scan, min_range_m, max_range_m)
    r, a = scan.ranges[ok], scan.angles[ok]
    pts = scan.T_base_laser.apply(np.column_stack((r * np.cos(a), r * np.sin(a))))
    odd = (np.flatnonzero(ok) % 2).astype(bool)
    return pts, odd


def sweep_span(scan: LaserScan) -> float:
    """Seconds from the scan's stamp (its first beam) to its last-measured beam; 0 without beam timing."""
    return max(0.0, (scan.beam_count - 1) * scan.time_increment)


def at_sweep_end(scan: LaserScan) -> LaserScan:
    """The scan stamped at the end of its sweep (the scan itself when it has no beam timing)."""
    span = sweep_span(scan)
    return replace(scan, stamp=scan.stamp + span) if span > 0.0 else scan


def beam_times(scan: LaserScan, min_range_m: float, max_range_m: float) -> FloatArray:
    """(M,) seconds (<= 0) from the end of the sweep back to when each of :func:`beam_points`' returns was
    measured (beam i at ``i * time_increment`` after the first; a negative increment measures the last first)."""
    index = np.flatnonzero(_usable(scan, min_range_m, max_range_m)).astype(np.float64)
    return index * scan.time_increment - sweep_span(scan)


def interlace_times(odd: BoolArray, delay_s: float) -> FloatArray:
    """(M,) seconds after the scan's mid time of each return of an interlaced scan (even sweep first)."""
    return np.where(odd, 0.5 * delay_s, -0.5 * delay_s)


def deskew(points: FloatArray, times: FloatArray | None, twist: FloatArray) -> FloatArray:
    """Returns seen at ``times`` moved to the pose at time 0.

    points: (M, 2) base frame, metres; times: (M,) seconds after the reference time, None for a scan taken
    at one instant (``points`` are returned as they are); twist: (vx, vy, omega) of the base in its own frame
    (m/s, rad/s). A point seen ``t`` seconds after the reference, from the pose ``exp(twist · t)``, is mapped
    by it (to first order in the motion).
    """
    if times is None or points.shape[0] == 0:
        return points
    dth = twist[2] * times
    c, s = np.cos(dth), np.sin(dth)
    out = np.empty_like(points)
    out[:, 0] = c * points[:, 0] - s * points[:, 1] + twist[0] * times
    out[:, 1] = s * points[:, 0] + c * points[:, 1] + twist[1] * times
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


@dataclass
class SweepMotion:
    """De-skewing sweeps where no front end tracks them (localization in a saved map): the twist is the last step
    between two posed scans over its time, in its frame; zero before two poses, after a scan with none, or across a
    gap longer than ``max_gap_s``. ``enabled`` False (a map made with ``frontend.deskew_sweep`` off): as they are."""

    enabled: bool = True
    max_gap_s: float = 1.0
    twist: FloatArray = field(default_factory=lambda: np.zeros(3))
    _last: tuple[SE2, float] | None = None

    def points(self, scan: LaserScan, min_range_m: float, max_range_m: float) -> tuple[float, FloatArray]:
        """(stamp, points (M, 2, base frame)) of the next scan: see :func:`swept_points`; as it is when not enabled."""
        if self.enabled:
            return swept_points(scan, min_range_m, max_range_m, self.twist)
        return scan.stamp, beam_points(scan, min_range_m, max_range_m)[0]

    def update(self, pose: SE2 | None, stamp: float) -> None:
        """The pose found for the scan stamped ``stamp`` (its sweep's end), None when it was not found."""
        last = self._last
        if pose is not None and last is not None and 0.0 < stamp - last[1] <= self.max_gap_s:
            self.twist = last[0].between(pose).as_vector() / (stamp - last[1])
        else:
            self.twist = np.zeros(3)
        self._last = None if pose is None else (pose, stamp)


def swept_points(scan: LaserScan, min_range_m: float, max_range_m: float,
                 twist: FloatArray) -> tuple[float, FloatArray]:
    """(stamp, points): a timed scan's returns (M, 2, base frame) moved to the end of its sweep by ``twist``
    (vx, vy, omega), stamped there, as the SLAM pipeline takes them; a scan without beam timing as it is."""
    points, _ = beam_points(scan, min_range_m, max_range_m)
    if scan.time_increment == 0.0:
        return scan.stamp, points
    moved = deskew(points, beam_times(scan, min_range_m, max_range_m), twist)
    return at_sweep_end(scan).stamp, moved
