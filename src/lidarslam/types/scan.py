"""One 2D lidar scan: ranges at known beam angles, turned into points."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lidarslam.errors import ScanError
from lidarslam.geometry import SE2


@dataclass(frozen=True)
class LaserScan:
    """A 2D lidar scan.

    ranges: (N,) metres; NaN, inf, 0 and values outside [range_min, range_max] are invalid returns.
    angles: (N,) radians in the sensor frame, counter-clockwise from the sensor's x axis.
    stamp: seconds.
    odom: the odometry pose of the robot base in the odometry frame, when the log has one.
    pose: a reference pose of the robot base (e.g. SLAM-corrected, or simulated ground truth).
    T_base_laser: where the laser sits on the robot base.
    time_increment: seconds between consecutive beams, as ``sensor_msgs/LaserScan`` has it: beam i is measured
        at ``stamp + i * time_increment``. A spinning scanner (Hokuyo, RPLIDAR, YDLIDAR) takes its sweep while the
        robot moves, so the SLAM front end moves each return to the stamp's pose; 0 when the log does not say.
    """

    ranges: NDArray[np.float64]
    angles: NDArray[np.float64]
    stamp: float = 0.0
    range_min: float = 0.0
    range_max: float = float("inf")
    odom: SE2 | None = None
    pose: SE2 | None = None
    T_base_laser: SE2 = field(default_factory=SE2.identity)
    time_increment: float = 0.0

    def __post_init__(self) -> None:
        ranges = np.asarray(self.ranges, dtype=np.float64).reshape(-1)
        angles = np.asarray(self.angles, dtype=np.float64).reshape(-1)
        if ranges.size == 0:
            raise ScanError("scan has no beams (ranges is empty)")
        if ranges.shape != angles.shape:
            raise ScanError(f"scan has {ranges.size} ranges but {angles.size} angles")
        if not np.all(np.isfinite(angles)):
            raise ScanError("scan angles contain NaN or inf")
        if not np.isfinite(self.stamp):
            raise ScanError(f"scan stamp {self.stamp} is not finite")
        if not math.isfinite(self.time_increment):
            raise ScanError(f"scan time_increment {self.time_increment} is not finite")
        if not (self.range_min >= 0.0 and self.range_max > self.range_min):
            raise ScanError(f"scan range limits [{self.range_min}, {self.range_max}] are invalid")
        object.__setattr__(self, "ranges", ranges)
        object.__setattr__(self, "angles", angles)

    @staticmethod
    def from_fov(
        ranges: ArrayLike,
        angle_min: float,
        angle_increment: float,
        **kwargs: object,
    ) -> LaserScan:
        """A scan whose beam i looks at ``angle_min + i * angle_increment``."""
        r = np.asarray(ranges, dtype=np.float64).reshape(-1)
        angles = angle_min + angle_increment * np.arange(r.size, dtype=np.float64)
        return LaserScan(ranges=r, angles=angles, **kwargs)  # type: ignore[arg-type]

    @property
    def beam_count(self) -> int:
        return int(self.ranges.size)

    def valid_mask(self) -> NDArray[np.bool_]:
        """True where the beam returned a usable range."""
        r = self.ranges
        with np.errstate(invalid="ignore"):
            return np.isfinite(r) & (r > 0.0) & (r >= self.range_min) & (r <= self.range_max)

    def points(self) -> NDArray[np.float64]:
        """Valid returns as (M, 2) points in the laser frame, metres, in beam order."""
        ok = self.valid_mask()
        r, a = self.ranges[ok], self.angles[ok]
        return np.column_stack((r * np.cos(a), r * np.sin(a)))

    def points_in_base(self) -> NDArray[np.float64]:
        """Valid returns as (M, 2) points in the robot base frame."""
        return self.T_base_laser.apply(self.points())

    def require_points(self, minimum: int, *, what: str = "scan") -> NDArray[np.float64]:
        """:meth:`points`, raising :class:`ScanError` when fewer than ``minimum`` are valid."""
        pts = self.points()
        if pts.shape[0] < minimum:
            raise ScanError(
                f"{what} has {pts.shape[0]} valid returns of {self.beam_count} beams; at least {minimum} needed"
            )
        return pts
