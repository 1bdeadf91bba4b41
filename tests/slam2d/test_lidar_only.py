"""Lidar only: by the config (``frontend.use_odometry = false``, what ``slam2d --no-odometry`` sets) it is the same
run as a log without odometry (the benchmark's condition (c) drops ``odom`` from every scan); a scan nothing fits
does not send the constant-velocity guess away."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lidarslam.geometry import SE2
from lidarslam.io.registry import read_scans
from lidarslam.scan2d import MatchResult
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.slam2d import Slam2D, Slam2DConfig
from lidarslam.slam2d.config import FrontEndConfig
from lidarslam.slam2d.frontend import FrontEnd
from lidarslam.slam2d.localmap import PointMap
from lidarslam.types import LaserScan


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


def _lost_frontend(fit: SE2, score: float, monkeypatch: pytest.MonkeyPatch) -> FrontEnd:
    """A lidar-only front end at rest at the origin, moving at 0.5 m/s, whose registration returns ``fit``."""
    frontend = FrontEnd(FrontEndConfig(correlative_guess=False))
    wall = np.column_stack([np.linspace(-5.0, 5.0, 200), np.full(200, 3.0)])
    frontend.set_local_map(PointMap(wall, np.tile([0.0, -1.0], (200, 1))))
    frontend.last_pose, frontend.last_stamp, frontend.velocity = SE2.identity(), 0.0, np.array([0.5, 0.0, 0.0])
    monkeypatch.setattr(
        frontend, "_register", lambda *args: MatchResult(fit, np.eye(3) * 1e-4, 10, True, "test", score=score)
    )
    monkeypatch.setattr(frontend, "_fallback", lambda *args: None)
    return frontend


def test_without_odometry_a_scan_nothing_fits_keeps_the_constant_velocity_guess(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    frontend = _lost_frontend(SE2(3.0, 1.0, 0.5), 0.05, monkeypatch)  # a fit to nothing, 3 m away
    result = frontend.track(np.zeros((50, 2)), 0.2, None)
    assert result.method == "predicted"
    assert result.T_world_scan.between(SE2(0.1, 0.0, 0.0)).translation_norm < 1e-9  # 0.5 m/s for 0.2 s
    assert frontend.velocity == pytest.approx([0.5, 0.0, 0.0])


def test_the_velocity_stays_within_the_fastest_plausible_motion(monkeypatch: pytest.MonkeyPatch) -> None:
    # A confident fit 0.17 m and 20 deg away over a 0.05 s stamp gap (YDLIDAR X4's first scans): 3.4 m/s, 7 rad/s.
    frontend = _lost_frontend(SE2(0.0, 0.17, math.radians(20.0)), 0.9, monkeypatch)
    frontend.track(np.zeros((50, 2)), 0.05, None)
    cfg = frontend.config
    assert math.hypot(*frontend.velocity[:2]) == pytest.approx(cfg.odom_max_speed_mps)
    assert frontend.velocity[2] == pytest.approx(cfg.odom_max_turn_rate_rps)


YDLIDAR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "lidar2d" / "ydlidar-x4" / "run-193828.dat"


@pytest.mark.skipif(not YDLIDAR.exists(), reason="../shared/data/lidar2d/ydlidar-x4 is not on this machine")
def test_a_ydlidar_run_without_odometry_stays_in_its_room() -> None:
    # 28 s of a robot that barely moves (0.8 m by its odometry), 30-200 returns a scan: lidar only, it ran 249 m
    # away when each poor fit set the next scan's guess.
    slam = Slam2D()
    for scan in read_scans(YDLIDAR):
        slam.add_scan(replace(scan, odom=None))
    slam.finish()
    xy = np.array([p.as_vector()[:2] for p in slam.poses()])
    assert float(np.ptp(xy, axis=0).max()) < 3.0


MIT_CSAIL = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "lidar2d" / "mit-csail" / "mit-csail.clf"


def _track_without_odometry(scans: list[LaserScan], range_max_m: float, hold_sigma_m: float) -> list[SE2]:
    config = Slam2DConfig.from_dict({"frontend": {"motion_hold_sigma_m": hold_sigma_m},
                                     "loop_closure": {"enabled": False}, "refine": {"enabled": False}})
    slam = Slam2D(config)
    for scan in scans:
        slam.add_scan(replace(scan, odom=None, range_max=min(scan.range_max, range_max_m)))
    slam.finish()
    return slam.poses()


@pytest.mark.skipif(not MIT_CSAIL.exists(), reason="../shared/data/lidar2d/mit-csail is not on this machine")
def test_a_short_range_scanner_without_odometry_keeps_walking_down_a_corridor() -> None:
    # mit-csail scans 480-620 (28 m, two corridors) seen to 8 m, as a cheap scanner sees them, and no odometry:
    # along the corridors the scans hold nothing, and a fit left free there slid back and stopped while the robot
    # walked on (its end 3.9 m from where the full-range scans put it). Held to the constant-velocity prediction
    # along the free direction, it ends within 0.1 m of it.
    scans = read_scans(MIT_CSAIL)[480:620]
    full = _track_without_odometry(scans, 80.0, 0.1)
    reached = full[0].between(full[-1])
    held = _track_without_odometry(scans, 8.0, 0.1)
    slid = _track_without_odometry(scans, 8.0, 0.0)
    assert reached.translation_norm > 15.0
    assert reached.between(held[0].between(held[-1])).translation_norm < 0.5
    assert reached.between(slid[0].between(slid[-1])).translation_norm > 2.0  # the failure the hold mends


def test_without_odometry_a_poor_fit_is_searched_again_over_the_fastest_turn_since_the_last_scan(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # the constant-velocity guess knows nothing of a turn that reversed: the fallback's window grows with the gap
    frontend = _lost_frontend(SE2(0.3, 0.0, 0.0), 0.3, monkeypatch)  # a poor fit (score under 0.5)
    windows: list[float] = []
    monkeypatch.setattr(frontend, "_fallback", lambda points, predicted, window_rad, prior: windows.append(window_rad))
    frontend.track(np.zeros((50, 2)), 0.64, None)
    cfg = frontend.config
    assert windows == [pytest.approx(cfg.fallback_window_rad + cfg.odom_max_turn_rate_rps * 0.64)]


@pytest.mark.skipif(not MIT_CSAIL.exists(), reason="../shared/data/lidar2d/mit-csail is not on this machine")
def test_every_third_scan_without_odometry_follows_a_turn_that_reversed() -> None:
    # mit-csail scans 1830-1929, every third (0.64 s apart), no odometry: at scan 1899 the robot turned -24 deg and
    # then +40 deg; the constant-velocity guess 64 deg off, the fallback's +-40 deg missed, and the fit slid 1.3 m
    # (then 2 m a scan). Each step of the odometry's is at most 0.8 m: none of ours may be much longer.
    scans = read_scans(MIT_CSAIL)[1830:1930:3]
    poses = _track_without_odometry(scans, 80.0, 0.1)
    odometry = [s.odom for s in scans]
    assert all(o is not None for o in odometry)
    for k in range(1, len(poses)):
        step = poses[k - 1].between(poses[k])
        logged = odometry[k - 1].between(odometry[k])  # type: ignore[union-attr]
        assert step.translation_norm < logged.translation_norm + 0.3, (k, step, logged)
