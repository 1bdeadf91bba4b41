"""The trapezoid experiment's measurement: a rough guess and the topology, never the true polygon."""

from __future__ import annotations

import numpy as np

from lidarslam.eval.trapezoid import TrapezoidConfig, run_trapezoid, trapezoid_scans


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
