"""The 2D SLAM pipeline on simulated worlds with exact ground truth."""

from __future__ import annotations

import math
import pickle
from dataclasses import replace

import numpy as np
import pytest

from lidarslam.errors import SlamError
from lidarslam.geometry import SE2
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.slam2d import Slam2D, Slam2DConfig
from lidarslam.types import LaserScan

PICKLE_AT = 380


def _errors_m(slam: Slam2D, scans: list[LaserScan]) -> np.ndarray:
    """Position errors of every pose after anchoring the estimate at the first true pose."""
    anchor = scans[0].pose
    assert anchor is not None
    est = [anchor @ p for p in slam.poses()]
    return np.array([math.hypot(e.x - s.pose.x, e.y - s.pose.y) for e, s in zip(est, scans, strict=True)])


def _loop_errors(slam: Slam2D, scans: list[LaserScan]) -> list[float]:
    """For every accepted loop edge, how far its relative pose is from the true one (metres)."""
    out = []
    for e in slam.graph_edges():
        if e.kind != "loop":
            continue
        a, b = scans[slam.keyframes[e.i].scan_index].pose, scans[slam.keyframes[e.j].scan_index].pose
        assert a is not None and b is not None
        out.append((a.between(b)).inverse().__matmul__(e.T_i_j).translation_norm)
    return out


@pytest.fixture(scope="module")
def office_run() -> tuple[list[LaserScan], Slam2D, bytes]:
    """A lap and a bit of the office with drifting odometry; the pipeline pickled at scan PICKLE_AT."""
    rng = np.random.default_rng(7)
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(450), rng)
    slam = Slam2D()
    blob = b""
    for k, scan in enumerate(scans):
        if k == PICKLE_AT:
            blob = pickle.dumps(slam)
        slam.add_scan(scan)
    slam.finish()
    return scans, slam, blob


def test_office_loop_is_accurate_and_closes(office_run: tuple[list[LaserScan], Slam2D, bytes]) -> None:
    scans, slam, _ = office_run
    errors = _errors_m(slam, scans)
    odometry = [scans[0].pose @ scans[0].odom.inverse() @ s.odom for s in scans]  # type: ignore[operator, union-attr]
    odo_err = max(math.hypot(o.x - s.pose.x, o.y - s.pose.y) for o, s in zip(odometry, scans, strict=True))  # type: ignore[union-attr]
    assert odo_err > 0.5  # the odometry alone drifts
    assert errors.max() < 0.1
    assert errors.mean() < 0.03
    metrics = slam.metrics_dict()
    assert metrics["closures_accepted"] >= 1
    assert max(_loop_errors(slam, scans)) < 0.1
    traj = slam.trajectory()
    assert len(traj) == len(scans)
    assert np.array_equal(traj.stamps, [s.stamp for s in scans])


def test_the_loops_weigh_the_odometry_once(office_run: tuple[list[LaserScan], Slam2D, bytes]) -> None:
    """With enough closed loops (here 3, the lap has 5) the odometry edges take the weight its misclosures show
    and the matches' edges their scans' own steps; the map is as good as with the run's own weighting."""
    scans, default, _ = office_run
    assert default.metrics.odometry_loop_scales is None  # 5 closures: below the default's 10
    slam = Slam2D(Slam2DConfig.from_dict({"odometry": {"loop_min_closures": 3}}))
    for scan in scans:
        slam.add_scan(scan)
    slam.finish()
    scales = slam.metrics_dict()["odometry_loop_scales"]
    assert scales is not None and all(0.01 <= k <= 100.0 for k in scales)
    swapped = [e for e in slam.graph_edges() if e.kind == "sequential" and e.j in slam._scan_only_steps]
    assert swapped and all(e.T_i_j == slam._scan_only_steps[e.j] for e in swapped)
    assert _errors_m(slam, scans).mean() < _errors_m(default, scans).mean() + 0.005


def test_pickled_mid_run_continues_identically(office_run: tuple[list[LaserScan], Slam2D, bytes]) -> None:
    scans, slam, blob = office_run
    copy = pickle.loads(blob)
    for scan in scans[PICKLE_AT:]:
        copy.add_scan(scan)
    copy.finish()
    assert copy.metrics.closures_accepted == slam.metrics.closures_accepted
    assert np.array_equal(copy.trajectory().poses, slam.trajectory().poses)


def test_corridor_accepts_no_false_closure() -> None:
    """Up and down a featureless corridor: every closure would be a guess along its axis."""
    out = [SE2(x, 0.0, 0.0) for x in np.arange(0.0, 24.0, 0.2)]
    turn = [SE2(24.0, 0.0, th) for th in np.linspace(0.0, math.pi, 30)[1:]]
    back = [SE2(x, 0.0, math.pi) for x in np.arange(24.0, -0.01, -0.2)[1:]]
    rng = np.random.default_rng(3)
    scans = simulate_sequence(worlds.corridor(), sensors.SICK_LMS, out + turn + back, rng)
    slam = Slam2D()
    for scan in scans:
        slam.add_scan(scan)
    slam.finish()
    metrics = slam.metrics_dict()
    assert metrics["closure_attempts"] > 0
    # A closure here can only say where across the corridor and which way round: it may be kept with its
    # axis freed, and then it must be right across the corridor and in heading, and bend nothing.
    for e in slam.graph_edges():
        if e.kind != "loop":
            continue
        a, b = scans[slam.keyframes[e.i].scan_index].pose, scans[slam.keyframes[e.j].scan_index].pose
        assert a is not None and b is not None
        err = a.between(b).inverse() @ e.T_i_j
        free = np.linalg.eigh(np.linalg.inv(e.information)[:2, :2])[1][:, -1]  # the freed direction
        across = abs(float(np.array([err.x, err.y]) @ np.array([-free[1], free[0]])))
        assert across < 0.1 and abs(err.theta) < math.radians(1.0)
    anchor = scans[0].pose
    assert anchor is not None
    truth = [s.pose for s in scans if s.pose is not None]
    est = [anchor @ p for p in slam.poses()]
    assert max(abs(e.y - t.y) for e, t in zip(est, truth, strict=True)) < 0.1
    heading_errors = [abs(math.remainder(e.theta - t.theta, math.tau)) for e, t in zip(est, truth, strict=True)]
    assert max(heading_errors) < math.radians(1)


def test_without_odometry_and_with_sparse_scans() -> None:
    rng = np.random.default_rng(5)
    scans = simulate_sequence(worlds.office(), sensors.HOKUYO_URG, worlds.office_path(120), rng, with_odometry=False)
    slam = Slam2D()
    for scan in scans:
        slam.add_scan(scan)
    slam.finish()
    assert _errors_m(slam, scans).max() < 0.15


def test_feature_matcher_as_the_first_guess() -> None:
    """frontend.feature_initial: lines and corners against the local map's, then point-to-line."""
    rng = np.random.default_rng(5)
    scans = simulate_sequence(worlds.office(), sensors.HOKUYO_URG, worlds.office_path(120), rng, with_odometry=False)
    slam = Slam2D(Slam2DConfig.from_dict({"frontend": {"feature_initial": True}}))
    for scan in scans:
        slam.add_scan(scan)
    slam.finish()
    assert slam.metrics_dict()["feature_guesses"] > 0.8 * len(scans)
    assert all(kf.features is not None and kf.features.line_count > 0 for kf in slam.keyframes)
    assert _errors_m(slam, scans).max() < 0.15


def test_no_usable_scans_is_an_error() -> None:
    slam = Slam2D()
    for k in range(5):
        slam.add_scan(LaserScan.from_fov(np.full(181, np.inf), -math.pi / 2, math.pi / 180, stamp=float(k)))
    with pytest.raises(SlamError, match="no usable scans"):
        slam.finish()


def test_duplicate_stamps_are_warned_and_indexed() -> None:
    rng = np.random.default_rng(2)
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(20), rng)
    scans = [replace(s, stamp=0.0) for s in scans]
    slam = Slam2D()
    for scan in scans:
        slam.add_scan(scan)
    slam.finish()
    assert any("stamp" in w for w in slam.metrics_dict()["warnings"])
    assert np.array_equal(slam.trajectory().stamps, np.arange(len(scans)))


def test_config_roundtrip_and_unknown_field(tmp_path: object) -> None:
    from pathlib import Path

    from lidarslam.errors import ConfigError

    folder = Path(str(tmp_path))
    cfg = Slam2DConfig.from_dict({"frontend": {"max_range_m": 20}, "loop_closure": {"enabled": False}})
    assert cfg.frontend.max_range_m == 20.0 and not cfg.loop_closure.enabled
    cfg.save(folder / "config.json")
    assert Slam2DConfig.load(folder / "config.json") == cfg
    (folder / "c.toml").write_text("[keyframes]\ndistance_m = 0.5\n")
    assert Slam2DConfig.load(folder / "c.toml").keyframes.distance_m == 0.5
    with pytest.raises(ConfigError, match="unknown field"):
        Slam2DConfig.from_dict({"frontend": {"max_rang": 1.0}})
    with pytest.raises(ConfigError, match="expected a number"):
        Slam2DConfig.from_dict({"grid": {"resolution_m": "fine"}})


def test_mit_csail_prefix_meets_the_relations(shared_data: object) -> None:
    """The first 400 scans of mit-csail (85 s of data) against the Freiburg relations inside them."""
    from pathlib import Path

    from lidarslam.eval.relations import Relations, read_relations, relation_errors
    from lidarslam.io.registry import read_scans

    folder = Path(str(shared_data)) / "lidar2d" / "mit-csail"
    if not (folder / "mit-csail.clf").exists() or not (folder / "mit-csail.relations").exists():
        pytest.skip(f"{folder} lacks mit-csail.clf or mit-csail.relations")
    scans = read_scans(folder / "mit-csail.clf")[:400]
    slam = Slam2D()
    for scan in scans:
        slam.add_scan(scan)
    slam.finish()
    rel = read_relations(folder / "mit-csail.relations")
    inside = (rel.t1 <= scans[-1].stamp) & (rel.t2 <= scans[-1].stamp)
    subset = Relations(rel.t1[inside], rel.t2[inside], [p for p, k in zip(rel.poses, inside, strict=True) if k])
    result = relation_errors(slam.trajectory(), subset)
    assert result.used == len(subset) > 100
    # Raw odometry scores 1.68 m / 5.07 deg over the whole log, Cartographer 0.032 m / 0.37 deg.
    # Measured (2026-12-24): 0.025 m / 0.517 deg (0.024 / 0.473 before the odometry edges were weighed by the
    # keyframe steps' own agreement with the matches; the whole log went 0.0294 / 0.341 -> 0.0291 / 0.336).
    assert result.trans_mean_m < 0.04
    assert result.rot_mean_deg < 0.55
    # The SICK's two interlaced 1-degree sweeps are one mirror turn apart (75 Hz: 13.3 ms), measured on the run.
    assert slam.interlace.delay_s is not None and 0.011 < slam.interlace.delay_s < 0.0155
