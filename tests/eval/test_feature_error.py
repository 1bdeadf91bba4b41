"""The seed's feature-error metric."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import EvalError
from lidarslam.eval.features import feature_error, scan_feature_error, segment_distances
from lidarslam.geometry import SE2
from lidarslam.scan2d.features import FeatureSet
from lidarslam.sim import sensors, simulate_scan, worlds
from lidarslam.types import LaserScan

Pt = tuple[float, float]


def feature_set(lines: list[tuple[Pt, Pt]], corners: list[Pt]) -> FeatureSet:
    ends = np.array(lines, dtype=np.float64).reshape(-1, 2, 2)
    d = ends[:, 1] - ends[:, 0]
    n = ends.shape[0]
    return FeatureSet(
        line_endpoints=ends, line_angles=np.arctan2(d[:, 1], d[:, 0]), line_lengths=np.hypot(d[:, 0], d[:, 1]),
        line_rms=np.zeros(n), line_counts=np.full(n, 20, dtype=np.intp), line_weights=np.ones(n),
        corner_points=np.array(corners, dtype=np.float64).reshape(-1, 2),
        corner_lines=np.full((len(corners), 2), -1, dtype=np.intp), corner_angles=np.full(len(corners), math.pi / 2),
        corner_weights=np.ones(len(corners)),
    )


def test_segment_distances() -> None:
    a = np.array([[[0.0, 0.0], [1.0, 0.0]]])
    b = np.array([[[2.0, 0.5], [3.0, 0.5]], [[0.5, -1.0], [0.5, 1.0]], [[0.2, 0.3], [0.8, 0.3]]])
    d = segment_distances(a, b)
    assert d.shape == (1, 3)
    assert d[0, 0] == pytest.approx(math.hypot(1.0, 0.5))
    assert d[0, 1] == 0.0  # they cross
    assert d[0, 2] == pytest.approx(0.3)


def test_known_errors_for_shifted_features() -> None:
    ref = feature_set([((0.0, 0.0), (4.0, 0.0)), ((4.0, 0.0), (4.0, 3.0))], [(4.0, 0.0)])
    # the current scan saw a shorter piece of the first wall, reversed, 2 cm off it; the corner 2 cm off too
    cur = feature_set([((3.0, 0.02), (1.0, 0.02)), ((4.0, 0.5), (4.0, 2.5))], [(4.0, 0.02)])
    r = feature_error(ref, cur, SE2.identity())
    assert r.corners == 1 and r.lines == 2 and r.count == 5
    assert r.matched_fraction == 1.0
    assert r.mean_m == pytest.approx(0.02 * 3 / 5)
    assert r.max_m == pytest.approx(0.02)
    # moving the current features by T_ref_cur first: 2 cm down cancels the offset of the first wall
    r2 = feature_error(ref, cur, SE2(0.0, -0.02, 0.0))
    assert r2.mean_m == pytest.approx(0.0, abs=1e-12)


def test_line_error_is_measured_over_the_overlap_only() -> None:
    # a short reference piece tilted by 2 deg: its line, extrapolated 4 m, would be 14 cm off the long wall
    tilt = math.radians(2.0)
    ref = feature_set([((0.0, 0.0), (0.5 * math.cos(tilt), 0.5 * math.sin(tilt)))], [])
    cur = feature_set([((0.0, 0.0), (4.0, 0.0))], [])
    r = feature_error(ref, cur, SE2.identity())
    assert r.lines == 1 and r.count == 2
    assert r.max_m == pytest.approx(0.5 * math.sin(tilt), rel=1e-3)  # at the end of the overlap, not at 4 m
    # pieces of one wall side by side (no overlap) compare at the nearest end
    side = feature_set([((0.6, 0.01), (2.0, 0.01))], [])
    flat = feature_set([((0.0, 0.0), (0.5, 0.0))], [])
    r2 = feature_error(flat, side, SE2.identity())
    assert r2.lines == 1 and r2.max_m == pytest.approx(0.01)


def test_gates_leave_far_features_unmatched() -> None:
    ref = feature_set([((0.0, 0.0), (4.0, 0.0))], [(0.0, 0.0)])
    cur = feature_set([((0.0, 1.0), (4.0, 1.0)), ((1.0, -0.1), (1.0, 0.5))], [(2.0, 2.0)])
    r = feature_error(ref, cur, SE2.identity())
    # the parallel wall is beyond the gate, the crossing one fails the orientation gate, the corner is far
    assert r.count == 0 and math.isnan(r.mean_m) and r.matched_fraction == 0.0


def test_on_simulated_scans_truth_beats_a_wrong_pose() -> None:
    world = worlds.office()
    path = worlds.office_path(3)
    rng = np.random.default_rng(7)
    a, b = (simulate_scan(world, sensors.SICK_LMS, p, rng) for p in path[:2])
    T = (a.pose @ a.T_base_laser).inverse() @ (b.pose @ b.T_base_laser)  # type: ignore[operator]
    good = scan_feature_error(a, b, T)
    bad = scan_feature_error(a, b, T @ SE2(0.05, 0.0, math.radians(1.0)))
    assert good.count >= 8 and good.mean_m < 0.01
    assert bad.mean_m > 2 * good.mean_m


def test_unusable_scan_raises_eval_error() -> None:
    empty = LaserScan.from_fov(np.full(50, np.inf), -1.0, 0.04)
    world = worlds.office()
    ok = simulate_scan(world, sensors.SICK_LMS, worlds.office_path(1)[0], None)
    with pytest.raises(EvalError):
        scan_feature_error(ok, empty, SE2.identity())
