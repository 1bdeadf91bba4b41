"""The simulator: exact ray casting, sensor models, noise statistics and the ready-made worlds."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from lidarslam.errors import ScanError
from lidarslam.geometry import SE2
from lidarslam.sim import World, polygon_segments, sensors, simulate_scan, simulate_sequence, worlds
from lidarslam.sim.simulate import noisy_odometry


def square_room(half: float = 2.0) -> World:
    return World(polygon_segments([(-half, -half), (half, -half), (half, half), (-half, half)]), name="square")


def test_ray_cast_matches_the_analytic_square() -> None:
    angles = np.linspace(-math.pi, math.pi, 1001, endpoint=False)
    ranges = square_room(2.0).cast_rays((0.0, 0.0), angles)
    expected = 2.0 / np.maximum(np.abs(np.cos(angles)), np.abs(np.sin(angles)))
    np.testing.assert_allclose(ranges, expected, rtol=0, atol=1e-12)


def test_ray_cast_off_centre_hits_the_nearest_wall_and_misses_give_inf() -> None:
    # one wall x = 3 from y = -1 to 1, a second behind it at x = 5
    world = World(np.array([[[3.0, -1.0], [3.0, 1.0]], [[5.0, -10.0], [5.0, 10.0]]]))
    origin = (1.0, 0.5)
    angles = np.array([0.0, math.atan2(-1.5, 2.0), math.atan2(2.0, 2.0), math.pi])
    r = world.cast_rays(origin, angles)
    assert r[0] == pytest.approx(2.0, abs=1e-12)  # front wall
    assert r[1] == pytest.approx(2.5, abs=1e-12)  # exactly the wall's lower end (3, -1)
    assert r[2] == pytest.approx(4.0 * math.sqrt(2.0), abs=1e-12)  # passes over the first wall, hits x = 5
    assert math.isinf(r[3])  # looks away from everything


def test_ray_cast_from_one_origin_per_beam() -> None:
    world = worlds.office()
    angles = np.linspace(-math.pi, math.pi, 200, endpoint=False)
    origins = np.column_stack((np.linspace(1.0, 3.0, 200), np.full(200, 1.0)))
    each = world.cast_rays(origins, angles)
    one_by_one = [world.cast_rays(o, a)[0] for o, a in zip(origins, angles, strict=True)]
    np.testing.assert_allclose(each, one_by_one, rtol=0, atol=1e-12)


def test_a_sweep_taken_while_turning_sees_each_beam_from_its_own_pose() -> None:
    """Beam i of a timed sweep is cast from the pose ``i * time_increment`` along the arc of the twist."""
    sensor = sensors.RPLIDAR_A2
    T, twist, dt = SE2(2.0, 1.0, 0.3), np.array([0.5, 0.0, 1.0]), 0.1 / sensor.beam_count
    scan = simulate_scan(worlds.office(), sensor, T, None, twist=twist, time_increment=dt)
    assert scan.time_increment == dt and scan.pose == T
    for i in (0, 400, 799):
        th = twist[2] * i * dt
        step = SE2(0.5 * math.sin(th) / twist[2], 0.5 * (1 - math.cos(th)) / twist[2], th) if i else SE2.identity()
        one = simulate_scan(worlds.office(), sensor, T @ step, None)
        assert scan.ranges[i] == pytest.approx(one.ranges[i], abs=1e-9)
    still = simulate_scan(worlds.office(), sensor, T, None)
    assert scan.ranges[0] == still.ranges[0] and not np.allclose(scan.ranges[400:], still.ranges[400:])


def test_simulated_points_lie_on_the_walls_at_the_true_pose() -> None:
    world = worlds.office()
    pose = worlds.office_path(40)[-1]
    scan = simulate_scan(world, sensors.RPLIDAR_A2, pose, rng=None, stamp=1.5)
    assert scan.pose == pose and scan.stamp == 1.5
    pts_world = pose.apply(scan.points_in_base())
    assert pts_world.shape[0] > 600
    assert world.distance_to_walls(pts_world).max() < 1e-9


def test_laser_mounting_offset_is_applied() -> None:
    sensor = sensors.SICK_LMS.with_(T_base_laser=SE2(0.3, 0.0, 0.0))
    scan = simulate_scan(square_room(2.0), sensor, SE2(0.0, 0.0, 0.0), rng=None)
    mid = scan.beam_count // 2  # the beam straight ahead
    assert scan.angles[mid] == pytest.approx(0.0)
    assert scan.ranges[mid] == pytest.approx(1.7, abs=1e-12)
    assert scan.T_base_laser == SE2(0.3, 0.0, 0.0)


@pytest.mark.parametrize(
    ("sensor", "beams", "fov_deg"),
    [
        (sensors.RPLIDAR_A2, 800, 360.0 - 0.45),
        (sensors.SICK_LMS, 361, 180.0),
        (sensors.HOKUYO_URG, 682, 681 * 360.0 / 1024),
    ],
)
def test_sensor_beam_counts_and_field_of_view(sensor: sensors.SensorModel, beams: int, fov_deg: float) -> None:
    assert sensor.beam_count == beams
    assert math.degrees(sensor.angles[-1] - sensor.angles[0]) == pytest.approx(fov_deg, abs=1e-9)
    assert np.allclose(np.diff(sensor.angles), sensor.angle_increment)
    scan = simulate_scan(square_room(1.5), sensor, SE2(0.1, -0.2, 0.3), np.random.default_rng(0))
    assert scan.beam_count == beams
    assert (scan.range_min, scan.range_max) == (sensor.range_min, sensor.range_max)


def test_rplidar_noise_is_one_percent_of_range() -> None:
    rng = np.random.default_rng(42)
    world, pose = square_room(3.0), SE2(0.4, -0.7, 0.2)
    truth = simulate_scan(world, sensors.RPLIDAR_A2, pose, rng=None).ranges
    rel = np.concatenate(
        [(simulate_scan(world, sensors.RPLIDAR_A2, pose, rng).ranges - truth) / truth for _ in range(30)]
    )
    assert abs(rel.mean()) < 0.001
    assert rel.std() == pytest.approx(0.01, rel=0.03)


def test_sick_noise_is_one_centimetre() -> None:
    rng = np.random.default_rng(7)
    world, pose = square_room(3.0), SE2(0.0, 0.0, 0.0)
    truth = simulate_scan(world, sensors.SICK_LMS, pose, rng=None).ranges
    err = np.concatenate([simulate_scan(world, sensors.SICK_LMS, pose, rng).ranges - truth for _ in range(40)])
    assert err.std() == pytest.approx(0.01, rel=0.04)


def test_no_return_conventions_and_range_limits() -> None:
    corridor = worlds.corridor()
    rng = np.random.default_rng(3)
    hok = simulate_scan(corridor, sensors.HOKUYO_URG, SE2(), rng)
    ahead = np.abs(hok.angles) < math.radians(10.0)  # down the corridor, far beyond 5.6 m
    assert np.all(hok.ranges[ahead] == 0.0) and not np.any(hok.valid_mask()[ahead])
    rp = simulate_scan(corridor, sensors.RPLIDAR_A2, SE2(), rng)
    along = np.abs(np.sin(rp.angles)) < 0.05
    assert np.all(np.isinf(rp.ranges[along]))
    assert np.abs(np.abs(rp.points()[:, 1]) - 1.0).max() < 0.06  # every return is a side wall (1 % noise)
    # closer than range_min: nothing
    near = simulate_scan(square_room(0.1), sensors.RPLIDAR_A2, SE2(), rng)
    assert not np.any(near.valid_mask())


def test_office_path_is_smooth_and_drivable() -> None:
    world = worlds.office()
    poses = worlds.office_path(500)
    assert len(poses) == 500
    xy = np.array([[p.x, p.y] for p in poses])
    steps = np.hypot(*np.diff(xy, axis=0).T)
    turns = np.degrees([abs(a.between(b).theta) for a, b in itertools.pairwise(poses)])
    assert steps.min() > 0.08 and steps.max() < 0.3
    assert turns.max() <= 5.1
    assert world.distance_to_walls(xy).min() > 0.5  # door jambs are 0.6 m from the centre line
    xmin, ymin, xmax, ymax = world.bounds
    assert np.all((xy > [xmin, ymin]) & (xy < [xmax, ymax]))
    # moving forward: each step is mostly along the heading
    lateral = [abs(a.between(b).y) for a, b in itertools.pairwise(poses)]
    assert max(lateral) < 0.02


def test_trapezoid_platform_edges_and_viewpoints() -> None:
    world = worlds.trapezoid_platform()
    edges = world.edge_lengths
    assert edges.size == 10
    assert edges.min() == pytest.approx(0.765) and edges.max() == pytest.approx(5.8)
    assert np.any(np.isclose(edges, 0.845))
    views = worlds.trapezoid_viewpoints(10, np.random.default_rng(5))
    xy = np.array([[p.x, p.y] for p in views])
    assert not np.any(world.inside_polygon(xy))
    platform = World(polygon_segments(world.polygon))  # type: ignore[arg-type]
    for pose in views:
        pts = pose.apply(simulate_scan(world, sensors.RPLIDAR_A2, pose, rng=None).points())
        on_platform = platform.distance_to_walls(pts) < 1e-9
        assert on_platform.sum() > 50  # every viewpoint sees the platform


def test_inside_polygon_even_odd() -> None:
    world = worlds.trapezoid_platform()
    inside = world.inside_polygon(np.array([[2.0, 1.0], [5.5, 0.3], [-1.0, 1.0], [3.5, 2.8], [2.0, 3.0]]))
    assert inside.tolist() == [True, True, False, False, True]


def test_sequence_odometry_drifts_but_pose_is_exact() -> None:
    poses = worlds.office_path(50)
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, poses, np.random.default_rng(1))
    assert [s.pose for s in scans] == poses
    assert scans[1].stamp == pytest.approx(1.0 / sensors.SICK_LMS.rate_hz)
    odo = [s.odom for s in scans]
    assert odo[0] == poses[0] and all(o is not None for o in odo)
    drift = [abs(o.x - p.x) + abs(o.y - p.y) for o, p in zip(odo, poses, strict=True) if o is not None]
    assert 0.0 < drift[-1] < 1.0
    exact = noisy_odometry(
        poses, np.random.default_rng(0), sigma_xy_per_m=0.0, sigma_theta_per_rad=0.0, sigma_theta_per_m=0.0
    )
    assert max(abs(a.between(b).x) + abs(a.between(b).y) for a, b in zip(exact, poses, strict=True)) < 1e-9


def test_bad_worlds_and_sensors_raise() -> None:
    with pytest.raises(ScanError, match="segments"):
        World(np.zeros((0, 2, 2)))
    with pytest.raises(ScanError, match="range limits"):
        sensors.RPLIDAR_A2.with_(range_min=5.0, range_max=1.0)
    with pytest.raises(ScanError, match="edge lengths"):
        _ = worlds.office().edge_lengths
