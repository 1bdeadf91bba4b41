"""The wheel-odometry degradation laid over a log's odometry (lidarslam.sim.odometry)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import ScanError
from lidarslam.geometry import SE2
from lidarslam.sim.odometry import degrade_odometry
from lidarslam.types import LaserScan


def scans_along(poses: list[SE2 | None]) -> list[LaserScan]:
    return [LaserScan.from_fov(np.full(8, 2.0), -math.pi, math.pi / 4, stamp=0.1 * k, odom=p, pose=p)
            for k, p in enumerate(poses)]  # fmt: skip


def straight_path(length_m: float, step_m: float = 0.1) -> list[SE2 | None]:
    return [SE2(k * step_m, 0.0, 0.0) for k in range(round(length_m / step_m) + 1)]


def winding_path(n: int = 60) -> list[SE2 | None]:
    return [SE2(0.3 * k, math.sin(0.2 * k), 0.05 * k) for k in range(n)]


def odoms(scans: list[LaserScan]) -> np.ndarray:
    return np.array([s.odom.as_vector() for s in scans if s.odom is not None])


def test_same_seed_gives_the_same_odometry_and_another_seed_another() -> None:
    scans = scans_along(winding_path())
    a, b = degrade_odometry(scans, seed=3), degrade_odometry(scans, seed=3)
    np.testing.assert_array_equal(odoms(a), odoms(b))
    assert not np.allclose(odoms(a), odoms(degrade_odometry(scans, seed=4)))


def test_no_noise_no_scale_no_drift_gives_the_logged_poses() -> None:
    scans = scans_along(winding_path())
    out = degrade_odometry(scans, seed=0, scale=0.0, drift_deg_per_m=0.0, sigma_xy_m=0.0, sigma_theta_deg=0.0)
    np.testing.assert_allclose(odoms(out), odoms(scans), atol=1e-12)


def test_only_odom_changes_and_the_first_scan_keeps_its_odometry() -> None:
    scans = scans_along(winding_path())
    out = degrade_odometry(scans, seed=1)
    assert out[0] is scans[0]
    for before, after in zip(scans, out, strict=True):
        assert after.pose == before.pose and after.stamp == before.stamp
        np.testing.assert_array_equal(after.ranges, before.ranges)


def test_heading_drift_on_a_straight_path_is_the_drift_per_metre() -> None:
    scans = scans_along(straight_path(20.0))
    out = degrade_odometry(scans, seed=0, scale=0.0, sigma_xy_m=0.0, sigma_theta_deg=0.0)
    last = out[-1].odom
    assert last is not None
    assert math.degrees(last.theta) / 20.0 == pytest.approx(1.5, rel=1e-6)
    # with the white noise on, the drift still shows (the noise averages out: 0.5° · √200 ≈ 7° of 30°)
    noisy = [degrade_odometry(scans, seed=s, scale=0.0).pop().odom for s in range(20)]
    mean_deg_per_m = float(np.mean([math.degrees(p.theta) for p in noisy if p is not None])) / 20.0
    assert mean_deg_per_m == pytest.approx(1.5, abs=0.15)


def test_scale_error_stretches_the_distance_travelled() -> None:
    scans = scans_along(straight_path(10.0))
    out = degrade_odometry(scans, seed=0, drift_deg_per_m=0.0, sigma_xy_m=0.0, sigma_theta_deg=0.0)
    assert out[-1].odom is not None
    assert out[-1].odom.x == pytest.approx(10.3, abs=1e-9)


def test_a_log_without_odometry_is_refused_naming_the_scan() -> None:
    poses = winding_path(10)
    poses[4] = None
    with pytest.raises(ScanError, match="scan 4 of 10 has no odometry"):
        degrade_odometry(scans_along(poses), seed=0)
    assert degrade_odometry([], seed=0) == []
