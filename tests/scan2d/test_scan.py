import numpy as np
import pytest

from lidarslam.errors import ScanError
from lidarslam.types import LaserScan


def test_points_skip_invalid_returns() -> None:
    scan = LaserScan.from_fov([1.0, np.nan, np.inf, 0.0, 2.0, 50.0], -np.pi / 2, np.pi / 5, range_max=10.0)
    pts = scan.points()
    assert pts.shape == (2, 2)
    np.testing.assert_allclose(np.hypot(pts[:, 0], pts[:, 1]), [1.0, 2.0])


def test_mismatched_lengths_are_named() -> None:
    with pytest.raises(ScanError, match="3 ranges but 2 angles"):
        LaserScan(ranges=np.ones(3), angles=np.zeros(2))


def test_empty_scan_is_rejected() -> None:
    with pytest.raises(ScanError, match="empty"):
        LaserScan(ranges=np.zeros(0), angles=np.zeros(0))


def test_require_points_names_the_shortfall() -> None:
    scan = LaserScan.from_fov([np.nan] * 10, 0.0, 0.1)
    with pytest.raises(ScanError, match="0 valid returns of 10 beams"):
        scan.require_points(3)


def test_beam_timing_must_be_finite() -> None:
    assert LaserScan.from_fov([1.0, 2.0], 0.0, 0.1).time_increment == 0.0  # unknown unless the log says
    with pytest.raises(ScanError, match="time_increment nan is not finite"):
        LaserScan.from_fov([1.0, 2.0], 0.0, 0.1, time_increment=float("nan"))
