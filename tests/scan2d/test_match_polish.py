"""The feature matcher's final polish: the compiled equations against their numpy definitions, the field's
gradient, and the polished pose on simulated scans (exact truth), in the sensor's and a map frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.geometry import SE2
from lidarslam.scan2d import _match_kernels as kernels
from lidarslam.scan2d.feature_matcher import FeatureMatcherConfig, match_features
from lidarslam.scan2d.features import FeatureSet, extract_features
from lidarslam.scan2d.point_refine import RefineConfig
from lidarslam.scan2d.polish import PolishConfig, polish_best, polish_pose, polyline_normal_equations
from lidarslam.sim import sensors, simulate_scan, worlds

OFFICE = worlds.office()
PATH = worlds.office_path(14)


def _pair(sensor: sensors.SensorModel, k: int, seed: int) -> tuple[FeatureSet, FeatureSet, SE2]:
    rng = np.random.default_rng(seed)
    a, b = (simulate_scan(OFFICE, sensor, p, rng) for p in PATH[k : k + 2])
    assert a.pose is not None and b.pose is not None
    return extract_features(a), extract_features(b), a.pose.inverse() @ b.pose


@pytest.mark.parametrize("sensor", [sensors.HOKUYO_URG, sensors.RPLIDAR_A2], ids=lambda s: s.name)
def test_fused_polish_equations_are_the_sum_of_their_two_terms(sensor: sensors.SensorModel) -> None:
    ref, cur, truth = _pair(sensor, 4, 27)
    T = truth @ SE2(0.02, -0.01, 0.005)
    floor2, k = 0.05**2, 1.0 / (2 * 0.03**2)
    pts = (cur.points, cur.normals, cur.point_sigma**2 + floor2, ref.points, ref.normals, ref.point_sigma**2 + floor2)
    H, g, n = kernels.polish_normal_equations(
        *pts, ref.bearings, T.x, T.y, T.theta, 0.3, 1.0 / 1.5**2, 0.5, 3, 0.25, 0.09**2, k)
    H1, g1 = kernels.point_normal_equations(
        *pts, ref.bearings, np.zeros(0, dtype=np.intp), T.x, T.y, T.theta, 0.3, 1.0 / 1.5**2, 0.5, 3)[:2]
    H2, g2, n2, _ = polyline_normal_equations(cur.points, ref.points, ref.bearings, T, 3, 0.5, 0.09)
    assert n == n2 > 0
    assert np.allclose(H, H1 + k * H2, rtol=1e-10) and np.allclose(g, g1 + k * g2, rtol=1e-10, atol=1e-12)


def test_polyline_gradient_is_that_of_half_the_squared_distances() -> None:
    ref, cur, truth = _pair(sensors.SICK_LMS, 6, 22)
    T = truth @ SE2(0.01, 0.005, 0.002)
    _, g, _, _ = polyline_normal_equations(cur.points, ref.points, ref.bearings, T, 3, 0.5, 0.2)
    h = 1e-6
    for axis in range(3):
        d = np.zeros(3)
        d[axis] = h
        plus = polyline_normal_equations(cur.points, ref.points, ref.bearings, SE2(*(T.as_vector() + d)), 3, 0.5, 0.2)
        minus = polyline_normal_equations(cur.points, ref.points, ref.bearings, SE2(*(T.as_vector() - d)), 3, 0.5, 0.2)
        assert plus[2] == minus[2]  # the same pairs on both sides
        assert 0.5 * (plus[3] - minus[3]) / (2 * h) == pytest.approx(g[axis], rel=1e-3, abs=1e-6)


@pytest.mark.parametrize("T_map_ref", [SE2.identity(), SE2(3.0, -1.0, 0.8)], ids=["sensor frame", "map frame"])
def test_polish_recovers_the_true_pose_of_noise_free_scans(T_map_ref: SE2) -> None:
    exact = sensors.HOKUYO_URG.with_(sigma_abs_m=0.0, sigma_rel=0.0)
    ref, cur, truth = _pair(exact, 2, 23)
    ref = ref.transformed(T_map_ref)
    truth = T_map_ref @ truth
    start = truth @ SE2(0.012, -0.008, math.radians(0.3))
    cfg = PolishConfig(iterations=30)
    out = polish_pose(ref, cur, start, 3.0, 1e-3, RefineConfig(), cfg)
    assert out is not None and out.matched > 0.5 * cur.points.shape[0] and out.iterations >= 2
    e = out.T_ref_cur.inverse() @ truth
    assert math.hypot(e.x, e.y) < 1e-3 and abs(math.degrees(e.theta)) < 0.02
    if T_map_ref != SE2.identity():
        # the same answer in the reference sensor's own frame
        local = polish_pose(ref.transformed(T_map_ref.inverse()), cur, T_map_ref.inverse() @ start, 3.0, 1e-3,
                            RefineConfig(), cfg)  # fmt: skip
        assert local is not None
        assert (T_map_ref @ local.T_ref_cur).as_vector() == pytest.approx(out.T_ref_cur.as_vector(), abs=1e-9)


def test_polish_improves_noisy_scans_from_either_side() -> None:
    ref, cur, truth = _pair(sensors.HOKUYO_URG, 3, 21)
    for off in (SE2(0.012, -0.008, math.radians(0.3)), SE2(-0.01, 0.012, math.radians(-0.3))):
        out = polish_pose(ref, cur, truth @ off, 3.0, 1e-3, RefineConfig(), PolishConfig(iterations=30))
        assert out is not None
        e = out.T_ref_cur.inverse() @ truth
        # the noisy optimum lies a few millimetres from the truth, whichever side the start is
        assert math.hypot(e.x, e.y) < 0.5 * math.hypot(off.x, off.y)
        assert abs(e.theta) < 0.5 * abs(off.theta)


def test_polish_declines_without_overlap() -> None:
    ref, cur, truth = _pair(sensors.SICK_LMS, 4, 24)
    far = truth @ SE2(40.0, 0.0, 0.0)
    assert polish_pose(ref, cur, far, 3.0, 1e-3, RefineConfig()) is None


def test_matcher_runs_the_polish_and_it_can_be_turned_off() -> None:
    ref, cur, truth = _pair(sensors.SICK_LMS, 8, 25)
    guess = truth @ SE2(0.05, -0.04, math.radians(2.0))
    on = match_features(ref, cur, guess)
    off = match_features(ref, cur, guess, FeatureMatcherConfig(polish=None))
    assert "polish_iterations" in on.details and "polish_iterations" not in off.details
    for res in (on, off):
        e = res.T_ref_cur.inverse() @ truth
        assert math.hypot(e.x, e.y) < 0.01 and abs(math.degrees(e.theta)) < 0.2
    assert on.T_ref_cur != off.T_ref_cur


def test_polish_best_prefers_the_first_start_unless_far_better_supported() -> None:
    ref, cur, truth = _pair(sensors.SICK_LMS, 5, 26)
    near, other_near = truth @ SE2(0.004, 0.0, 0.001), truth @ SE2(-0.003, 0.004, 0.0)
    wrong = truth @ SE2(0.35, 0.2, 0.15)
    cfg, rcfg = PolishConfig(), RefineConfig()
    out, k = polish_best(ref, cur, [wrong, near], 3.0, 1e-3, rcfg, cfg, 0.1)
    assert k == 1 and out is not None
    e = out.T_ref_cur.inverse() @ truth
    assert math.hypot(e.x, e.y) < 0.01
    # two good starts: similar support, the first is kept
    assert polish_best(ref, cur, [near, other_near], 3.0, 1e-3, rcfg, cfg, 0.1)[1] == 0
    # a start the polish cannot use is skipped
    assert polish_best(ref, cur, [truth @ SE2(40.0, 0.0, 0.0), near], 3.0, 1e-3, rcfg, cfg, 0.1)[1] == 1
    assert polish_best(ref, cur, [truth @ SE2(40.0, 0.0, 0.0)], 3.0, 1e-3, rcfg, cfg, 0.1) == (None, -1)
