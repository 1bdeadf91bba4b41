"""The trapezoid experiment's measurement: a rough guess and the topology, never the true polygon."""

from __future__ import annotations

import numpy as np

from lidarslam.experiments.trapezoid import TrapezoidConfig, run_trapezoid, trapezoid_scans


def test_the_guess_does_not_set_the_lengths() -> None:
    exact = run_trapezoid(1, TrapezoidConfig(methods=(), guess_error_m=0.0))
    rough = run_trapezoid(1, TrapezoidConfig(methods=(), guess_error_m=0.06))
    a, b = exact.rows[0].edges, rough.rows[0].edges
    assert exact.rows[0].method == "ground_truth" and a.measured_count == 10
    # the passes assign by their own measurement: a guess 6 cm off converges to the same edges
    assert np.allclose(a.measured_m, b.measured_m, atol=1e-6)
    # exact poses leave only the sensor's 1 % noise: well under 1 % mean, every edge within 3 %
    assert a.mean_rel_err < 0.01 and a.max_rel_err < 0.03


def test_viewpoints_keep_their_clearance() -> None:
    from lidarslam.sim import worlds
    from lidarslam.sim.world import World, polygon_segments

    platform = World(polygon_segments(worlds.PLATFORM_VERTICES), polygon=worlds.PLATFORM_VERTICES)
    scans = trapezoid_scans(0, TrapezoidConfig(view_clearance_m=(1.0, 2.0)))
    xy = np.array([[s.pose.x, s.pose.y] for s in scans if s.pose is not None])
    d = platform.distance_to_walls(xy)
    assert xy.shape[0] == 10 and np.all((d >= 1.0) & (d <= 2.0))


def test_noise_free_scans_at_exact_poses_measure_exactly() -> None:
    from lidarslam.eval.segments import measure_polygon_edges
    from lidarslam.experiments.trapezoid import _merged_world_points
    from lidarslam.geometry import SE2
    from lidarslam.sim import sensors, simulate_scan, worlds

    world = worlds.trapezoid_platform()
    poses = worlds.trapezoid_viewpoints(10, np.random.default_rng(1))
    scans = [simulate_scan(world, sensors.RPLIDAR_A2, p, None) for p in poses]
    T_0_k = [poses[0].inverse() @ p for p in poses]
    pts, ranges, dirs = _merged_world_points(scans, T_0_k)
    n0 = int(scans[0].valid_mask().sum())  # scan 0's returns come first: their ranges from its sensor
    assert np.allclose(np.hypot(*(pts[:n0] - np.array([poses[0].x, poses[0].y])).T), ranges[:n0])
    assert np.allclose(np.einsum("ij,ij->i", pts[:n0] - np.array([poses[0].x, poses[0].y]), dirs[:n0]), ranges[:n0])
    guess = worlds.PLATFORM_VERTICES + np.random.default_rng(4).uniform(-0.05, 0.05, (10, 2))
    r = measure_polygon_edges(pts, guess, ranges=ranges, directions=dirs, true_lengths_m=world.edge_lengths)
    assert r.measured_count == 10 and r.max_rel_err < 1e-9
    # the same cloud with one scan turned by 1 degree about its sensor: the lengths it touches move
    T_bad = list(T_0_k)
    T_bad[5] = T_0_k[5] @ SE2(0.0, 0.0, np.radians(1.0))
    pts_b, ranges_b, dirs_b = _merged_world_points(scans, T_bad)
    rb = measure_polygon_edges(pts_b, guess, ranges=ranges_b, directions=dirs_b, true_lengths_m=world.edge_lengths)
    assert np.nanmax(rb.rel_err) > 3e-3
