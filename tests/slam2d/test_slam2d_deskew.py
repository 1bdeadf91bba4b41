"""Interlaced sweeps: simulated SICK scans whose odd beams are taken a known delay after the even ones."""

from __future__ import annotations

import numpy as np
import pytest

from lidarslam.geometry import SE2
from lidarslam.sim import sensors, simulate_scan, worlds
from lidarslam.slam2d import Slam2D, Slam2DConfig
from lidarslam.slam2d.config import FrontEndConfig
from lidarslam.slam2d.deskew import InterlaceCalibration, beam_points, deskew_interlaced
from lidarslam.types import LaserScan

DELAY_S = 1.0 / 75.0


def _interlaced_scan(T_mid: SE2, twist: np.ndarray, delay_s: float, rng: np.random.Generator | None) -> LaserScan:
    """Even beams seen from the pose ``delay/2`` before ``T_mid``, odd beams from ``delay/2`` after it."""
    world = worlds.office()
    before = simulate_scan(world, sensors.SICK_LMS, T_mid @ SE2.from_vector(-0.5 * delay_s * twist), rng)
    after = simulate_scan(world, sensors.SICK_LMS, T_mid @ SE2.from_vector(0.5 * delay_s * twist), rng)
    ranges = before.ranges.copy()
    ranges[1::2] = after.ranges[1::2]
    return LaserScan(ranges=ranges, angles=before.angles, range_max=before.range_max, pose=T_mid)


def _wall_distance(points: np.ndarray) -> np.ndarray:
    """Distance (N,) of world points (N, 2) to the nearest wall segment of the office."""
    seg = worlds.office().segments
    a, d = seg[:, 0, :], seg[:, 1, :] - seg[:, 0, :]
    q = points[:, None, :] - a[None, :, :]
    u = np.clip((q * d[None]).sum(-1) / np.maximum((d * d).sum(-1), 1e-12)[None], 0.0, 1.0)
    return np.asarray(np.linalg.norm(q - u[..., None] * d[None], axis=-1).min(axis=1))


def test_deskew_moves_both_sweeps_to_the_mid_pose() -> None:
    twist = np.array([1.2, 0.0, 1.0])  # 1.2 m/s and 57 deg/s: the halves are 1.6 cm and 0.76 deg apart
    T_mid = SE2(2.0, 1.0, 0.3)
    scan = _interlaced_scan(T_mid, twist, DELAY_S, None)
    raw, odd = beam_points(scan, 0.05, 40.0)
    fixed = deskew_interlaced(raw, odd, twist, DELAY_S)
    # Every point seen from the mid pose lies on a wall: its distance to the nearest wall segment.
    walls_raw = _wall_distance(T_mid.apply(raw))
    walls_fixed = _wall_distance(T_mid.apply(fixed))
    for half in (odd, ~odd):
        assert np.median(walls_raw[half]) > 0.004
        assert np.median(walls_fixed[half]) < 0.05 * np.median(walls_raw[half])
    assert deskew_interlaced(raw, odd, twist, 0.0) is raw


@pytest.mark.parametrize(("delay_s", "expect_on"), [(DELAY_S, True), (0.0, False)])
def test_calibration_measures_the_delay(delay_s: float, expect_on: bool) -> None:
    rng = np.random.default_rng(3)
    cal = InterlaceCalibration(FrontEndConfig(interlace_samples=30))
    path = worlds.office_path(60)
    for k, T in enumerate(path):
        twist = np.array([1.0, 0.0, 0.8 if k % 2 else -0.6])
        scan = _interlaced_scan(T, twist, delay_s, rng)
        cal.observe(*beam_points(scan, 0.05, 40.0), twist)
        if cal.delay_s is not None:
            break
    assert cal.delay_s is not None and cal.samples == 30
    if expect_on:
        assert cal.delay_s == pytest.approx(delay_s, rel=0.15)
    else:
        assert cal.delay_s == 0.0 or abs(cal.delay_s) < 1e-3


def test_a_fixed_delay_skips_the_calibration() -> None:
    cal = InterlaceCalibration(FrontEndConfig(interlace_delay_s=0.01))
    assert cal.delay_s == 0.01
    slam = Slam2D(Slam2DConfig.from_dict({"frontend": {"interlace_delay_s": 0.0}}))
    assert slam.interlace.delay_s == 0.0
