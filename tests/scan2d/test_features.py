"""Line and corner features: exact walls of a synthetic room, weights, transforms, unions, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import ScanError
from lidarslam.geometry import SE2
from lidarslam.scan2d.features import FeatureSet, extract_features
from lidarslam.sim import World, box_segments, sensors, simulate_scan
from lidarslam.types import LaserScan

ROOM = World.from_parts([box_segments(0.0, 0.0, 8.0, 5.0)], name="room")
POSE = SE2(0.5, 0.3, 0.2)
# room corners in the world frame, and seen from the sensor
WORLD_CORNERS = np.array([[4.0, 2.5], [-4.0, 2.5], [-4.0, -2.5], [4.0, -2.5]])


def _room_scan(sensor: object, *, noise: bool, seed: int = 0) -> LaserScan:
    s = sensor if noise else sensor.with_(sigma_rel=0.0, sigma_abs_m=0.0)  # type: ignore[attr-defined]
    return simulate_scan(ROOM, s, POSE, np.random.default_rng(seed))  # type: ignore[arg-type]


def _wall_angle_error(angles: np.ndarray) -> np.ndarray:
    """Distance of each line direction (world frame) to the nearest axis direction, radians."""
    a = (angles + POSE.theta) % (math.pi / 2)
    return np.minimum(a, math.pi / 2 - a)


@pytest.mark.parametrize("noise", [False, True])
def test_sick_room_walls_and_corners(noise: bool) -> None:
    fs = extract_features(_room_scan(sensors.SICK_LMS, noise=noise))
    # the SICK (180 deg) sees the right wall whole and parts of the top and bottom walls
    assert fs.line_count == 3
    assert fs.corner_count == 2
    tol_ang = 1e-6 if not noise else math.radians(0.3)
    assert np.all(_wall_angle_error(fs.line_angles) < tol_ang)
    right = int(np.argmax(fs.line_lengths))
    # endpoints are the extreme returns projected on the line: at most about a beam spacing (~6 cm at
    # these corners) short of the true corner at each end; the corner itself is exact
    assert 5.0 - 0.16 < fs.line_lengths[right] <= 5.0 + 1e-9
    expected = POSE.inverse().apply(WORLD_CORNERS[[0, 3]])
    for c in expected:
        d = np.min(np.hypot(*(fs.corner_points - c).T))
        assert d < (0.03 if noise else 1e-6)
    assert np.allclose(fs.corner_angles, math.pi / 2, atol=math.radians(1.0))
    assert np.all((fs.line_weights > 0.0) & (fs.line_weights <= 1.0))
    assert np.all((fs.corner_weights > 0.0) & (fs.corner_weights <= 1.0))


def test_rplidar_sees_all_four_corners_with_one_percent_noise() -> None:
    fs = extract_features(_room_scan(sensors.RPLIDAR_A2, noise=True, seed=1))
    expected = POSE.inverse().apply(WORLD_CORNERS)
    found = [float(np.min(np.hypot(*(fs.corner_points - c).T))) for c in expected]
    assert max(found) < 0.06, found
    long = fs.line_lengths > 1.0
    assert np.all(_wall_angle_error(fs.line_angles[long]) < math.radians(1.0))
    # the walls add up to the room's perimeter seen minus the bits lost at the corners
    assert fs.line_lengths[long].sum() == pytest.approx(26.0, rel=0.05)


def test_hokuyo_room_endpoints_on_the_walls() -> None:
    fs = extract_features(_room_scan(sensors.HOKUYO_URG, noise=True, seed=2))
    ends_world = POSE.apply(fs.line_endpoints.reshape(-1, 2))
    d = np.minimum(np.abs(np.abs(ends_world[:, 0]) - 4.0), np.abs(np.abs(ends_world[:, 1]) - 2.5))
    assert np.all(d < 0.05)


def test_long_clean_wall_weighs_more_than_short_noisy_one() -> None:
    rng = np.random.default_rng(4)
    bearings = np.radians(np.arange(-90.0, 90.5, 0.5))
    # a long wall at x = 3 on the right half, a short noisy box face on the left
    r_long = 3.0 / np.cos(bearings)
    scan_pts = np.column_stack((r_long * np.cos(bearings), r_long * np.sin(bearings)))
    keep = (bearings > -0.2) & (bearings < 0.9)
    short = np.column_stack((np.full(12, 2.0), np.linspace(-1.2, -0.9, 12))) + rng.normal(0, 0.01, (12, 2))
    pts = np.vstack((short, scan_pts[keep]))
    fs = extract_features(pts)
    assert fs.line_count == 2
    order = np.argsort(fs.line_lengths)
    assert fs.line_weights[order[-1]] > 2.0 * fs.line_weights[order[0]]


def test_transformed_matches_features_of_transformed_points() -> None:
    fs = extract_features(_room_scan(sensors.SICK_LMS, noise=False))
    T = SE2(1.0, -2.0, 0.7)
    moved = fs.transformed(T)
    assert np.allclose(moved.line_endpoints.reshape(-1, 2), T.apply(fs.line_endpoints.reshape(-1, 2)))
    assert np.allclose(moved.corner_points, T.apply(fs.corner_points))
    assert np.allclose(moved.points, T.apply(fs.points))
    d = moved.line_endpoints[:, 1] - moved.line_endpoints[:, 0]
    assert np.allclose(np.arctan2(d[:, 1], d[:, 0]), moved.line_angles)
    assert moved.origin is not None and moved.origin.x == pytest.approx(1.0)
    back = moved.transformed(T.inverse())
    assert np.allclose(back.line_endpoints, fs.line_endpoints)
    assert np.array_equal(back.line_weights, fs.line_weights)


def test_concat_and_filtered_keep_corner_links() -> None:
    a = extract_features(_room_scan(sensors.SICK_LMS, noise=False))
    b = extract_features(_room_scan(sensors.RPLIDAR_A2, noise=False))
    u = FeatureSet.concat([a, b])
    assert u.line_count == a.line_count + b.line_count
    assert u.corner_count == a.corner_count + b.corner_count
    assert u.origin is None
    assert np.array_equal(u.corner_lines[a.corner_count :], b.corner_lines + a.line_count)
    # a corner lies on both of its lines
    for fs in (a, b, u):
        for c, (i, j) in zip(fs.corner_points, fs.corner_lines, strict=True):
            for k in (i, j):
                p, q = fs.line_endpoints[k]
                n = np.array([-(q - p)[1], (q - p)[0]]) / np.linalg.norm(q - p)
                assert abs(float((c - p) @ n)) < 1e-6
    light = float(np.sort(u.line_weights)[2])
    f = u.filtered(light + 1e-12)
    assert f.line_count == u.line_count - 3
    assert np.all(f.corner_lines < f.line_count)
    assert FeatureSet.concat([]).line_count == 0
    first = a.line(0)
    assert first.length_m == pytest.approx(float(a.line_lengths[0]))
    assert len(a.corners()) == a.corner_count


def test_bad_scans_raise_scan_error() -> None:
    angles = np.linspace(-1.0, 1.0, 50)
    with pytest.raises(ScanError, match="valid returns"):
        extract_features(LaserScan(ranges=np.full(50, np.nan), angles=angles))
    with pytest.raises(ScanError, match="valid returns"):
        extract_features(LaserScan(ranges=np.r_[np.ones(3), np.zeros(47)], angles=angles))
    with pytest.raises(ScanError, match="NaN"):
        extract_features(np.array([[1.0, 0.0]] * 9 + [[np.inf, 0.0]]))
    with pytest.raises(ScanError, match="shape"):
        extract_features(np.zeros((10, 3)))
    with pytest.raises(ScanError, match="a line needs"):
        extract_features(np.zeros((2, 2)))


def test_scan_with_inf_ranges_still_extracts() -> None:
    scan = _room_scan(sensors.SICK_LMS, noise=False)
    r = scan.ranges.copy()
    r[100:140] = np.inf  # no returns over a stretch: a break, not a crash
    r[5] = np.nan
    fs = extract_features(LaserScan(ranges=r, angles=scan.angles))
    assert fs.line_count >= 3


@pytest.mark.parametrize("sensor", [sensors.SICK_LMS, sensors.RPLIDAR_A2], ids=lambda s: s.name)
def test_compiled_extraction_matches_the_staged_one(sensor: object) -> None:
    from lidarslam.scan2d.features import FeatureConfig, extract_staged, scan_points
    from lidarslam.sim import worlds

    rng = np.random.default_rng(4)
    for pose in worlds.office_path(4):
        scan = simulate_scan(worlds.office(), sensor, pose, rng)  # type: ignore[arg-type]
        # a few dropped returns, as real scans have
        ranges = scan.ranges.copy()
        ranges[rng.choice(ranges.size, 15, replace=False)] = np.nan
        scan = LaserScan(ranges=ranges, angles=scan.angles, range_min=scan.range_min, range_max=scan.range_max)
        fast = extract_features(scan)
        slow = extract_staged(*scan_points(scan, minimum=6), FeatureConfig())
        assert fast.line_count >= 3 and fast.points.shape[0] > 300
        for name, value in fast.__dict__.items():
            if isinstance(value, np.ndarray):
                assert np.allclose(value, getattr(slow, name), rtol=1e-12, atol=1e-12), name
