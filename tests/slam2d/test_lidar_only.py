"""Lidar only by the config (``frontend.use_odometry = false``, what ``slam2d --no-odometry`` sets) is the same
run as a log without odometry (the benchmark's condition (c) drops ``odom`` from every scan)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.slam2d import Slam2D, Slam2DConfig


def test_use_odometry_false_equals_a_log_without_odometry() -> None:
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(120), np.random.default_rng(2))
    cfg = Slam2DConfig()
    runs = []
    for config, given in ((replace(cfg, frontend=replace(cfg.frontend, use_odometry=False)), scans),
                          (cfg, [replace(s, odom=None) for s in scans])):  # fmt: skip
        slam = Slam2D(config)
        for scan in given:
            slam.add_scan(scan)
        slam.finish()
        runs.append(slam)
    assert np.array_equal(runs[0].trajectory().poses, runs[1].trajectory().poses)
    assert [e.kind for e in runs[0].graph_edges()] == [e.kind for e in runs[1].graph_edges()]
    assert "odometry" not in {e.kind for e in runs[0].graph_edges()}
