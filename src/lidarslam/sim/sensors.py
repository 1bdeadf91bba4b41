"""Models of real 2D lidars: beam angles, range limits, rate and range noise.

Figures from the makers' data sheets:

- Slamtec RPLIDAR A2: 0.15-12 m, 360 deg at 10 Hz with 8000 samples/s, so 800 beams 0.45 deg apart; range
  accuracy about 1 % of the range. No return is reported as ``inf`` (the rplidar_ros convention).
- SICK LMS 2xx: 180 deg in 0.5 deg steps (361 beams), up to 80 m, about 1 cm systematic error; as recorded in
  CARMEN logs. No return is reported as ``inf`` here (CARMEN logs write the max reading, e.g. 81.9 m).
- Hokuyo URG-04LX: 682 beams 360/1024 deg apart (239.4 deg, "240 deg"), 0.02-5.6 m, 10 Hz; +-10 mm up to 1 m,
  1 % of the range beyond.
  No return is reported as ``0`` (the sensor's error codes are below 20 mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ScanError
from lidarslam.geometry import SE2


@dataclass(frozen=True)
class SensorModel:
    """A 2D lidar.

    angles: (N,) rad beam directions in the laser frame, counter-clockwise from its x axis.
    range_min, range_max: metres; returns outside are reported as ``no_return``.
    rate_hz: scans per second.
    sigma_abs_m, sigma_rel: range noise sigma = max(sigma_abs_m, sigma_rel * range), metres.
    no_return: the range written for a beam without return (``inf`` or ``0.0``).
    dropout: probability that a beam which hits a wall still returns nothing.
    T_base_laser: where the laser sits on the robot base.
    """

    name: str
    angles: NDArray[np.float64]
    range_min: float
    range_max: float
    rate_hz: float
    sigma_abs_m: float = 0.0
    sigma_rel: float = 0.0
    no_return: float = math.inf
    dropout: float = 0.0
    T_base_laser: SE2 = field(default_factory=SE2.identity)

    def __post_init__(self) -> None:
        a = np.asarray(self.angles, dtype=np.float64).reshape(-1)
        if a.size == 0 or not np.all(np.isfinite(a)):
            raise ScanError(f"sensor {self.name!r} needs finite, non-empty beam angles")
        if not (0.0 <= self.range_min < self.range_max):
            raise ScanError(f"sensor {self.name!r} range limits [{self.range_min}, {self.range_max}] are invalid")
        if self.sigma_abs_m < 0.0 or self.sigma_rel < 0.0 or not (0.0 <= self.dropout < 1.0):
            raise ScanError(f"sensor {self.name!r} noise parameters must be non-negative (dropout < 1)")
        if not (self.no_return == 0.0 or math.isinf(self.no_return)):
            raise ScanError(f"sensor {self.name!r} no_return must be 0 or inf, got {self.no_return}")
        object.__setattr__(self, "angles", a)

    @property
    def beam_count(self) -> int:
        return int(self.angles.size)

    @property
    def angle_increment(self) -> float:
        """Angle between consecutive beams, rad (0 for a one-beam sensor)."""
        return float(self.angles[1] - self.angles[0]) if self.angles.size > 1 else 0.0

    def range_sigma(self, ranges: NDArray[np.float64]) -> NDArray[np.float64]:
        """Range noise sigma (N,) metres at true ranges (N,) metres."""
        return np.maximum(self.sigma_abs_m, self.sigma_rel * np.asarray(ranges, dtype=np.float64))

    def with_(self, **changes: object) -> SensorModel:
        """A copy with some fields changed (e.g. ``sigma_rel=0.0`` for a noise-free sensor)."""
        from dataclasses import replace

        return replace(self, **changes)  # type: ignore[arg-type]


def _fov_angles(angle_min_deg: float, angle_max_deg: float, count: int, *, full_turn: bool) -> NDArray[np.float64]:
    if full_turn:  # a full turn: the last beam stops one step short of the first
        return np.asarray(np.deg2rad(angle_min_deg) + np.arange(count) * (2.0 * np.pi / count), dtype=np.float64)
    return np.asarray(np.deg2rad(np.linspace(angle_min_deg, angle_max_deg, count)), dtype=np.float64)


# The URG-04LX steps 1024 to a turn; 682 beams centred on the x axis (as in the hokuyo-urg-mines log).
URG_ANGLES = np.asarray((np.arange(682) - 340.5) * (2.0 * np.pi / 1024.0), dtype=np.float64)

RPLIDAR_A2 = SensorModel(
    name="RPLIDAR A2",
    angles=_fov_angles(-180.0, 180.0, 800, full_turn=True),
    range_min=0.15,
    range_max=12.0,
    rate_hz=10.0,
    sigma_abs_m=0.0,
    sigma_rel=0.01,
    no_return=math.inf,
)

SICK_LMS = SensorModel(
    name="SICK LMS",
    angles=_fov_angles(-90.0, 90.0, 361, full_turn=False),
    range_min=0.0,
    range_max=80.0,
    rate_hz=37.5,
    sigma_abs_m=0.01,
    sigma_rel=0.0,
    no_return=math.inf,
)

HOKUYO_URG = SensorModel(
    name="Hokuyo URG-04LX",
    angles=URG_ANGLES,
    range_min=0.02,
    range_max=5.6,
    rate_hz=10.0,
    sigma_abs_m=0.01,
    sigma_rel=0.01,
    no_return=0.0,
)

ALL: dict[str, SensorModel] = {"rplidar_a2": RPLIDAR_A2, "sick_lms": SICK_LMS, "hokuyo_urg": HOKUYO_URG}
