"""Multi-view refinement (experiments/multiview.py): virtual scans and re-alignment, on noise-free scans with exact
poses, and the trapezoid experiment's second protocol."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import EvalError
from lidarslam.experiments.multiview import MultiViewConfig, refine_to_others, virtual_scan
from lidarslam.experiments.trapezoid import PAIRWISE, VIRTUAL_SCAN, TrapezoidConfig, run_trapezoid
from lidarslam.geometry import SE2
from lidarslam.scan2d.matcher import library_matcher
from lidarslam.sim import sensors, simulate_scan, worlds
from lidarslam.sim.world import World, polygon_segments
from lidarslam.types.scan import LaserScan


@pytest.fixture(scope="module")
def clean_views() -> tuple[list[LaserScan], list[SE2]]:
    """Ten noise-free RPLIDAR scans of the platform and their exact T_0_k (laser frames, scan 0's)."""
    poses = worlds.trapezoid_viewpoints(10, np.random.default_rng(3))
    scans = [simulate_scan(worlds.trapezoid_platform(), sensors.RPLIDAR_A2, p, None) for p in poses]
    return scans, [poses[0].inverse() @ p for p in poses]


def test_virtual_scan_of_exact_others_is_the_scan_itself(clean_views: tuple[list[LaserScan], list[SE2]]) -> None:
    scans, T = clean_views
    for k in (1, 6):
        others = [j for j in range(10) if j != k]
        v = virtual_scan([scans[j] for j in others], [T[k].inverse() @ T[j] for j in others], scans[k])
        assert np.array_equal(v.angles, scans[k].angles)
        both = np.isfinite(v.ranges) & np.isfinite(scans[k].ranges)
        assert both.sum() > 0.7 * scans[k].beam_count  # most of what scan k sees, another two saw
        err = np.abs(v.ranges[both] - scans[k].ranges[both])
        # the surfaces others saw are where scan k sees them: sub-mm but at a few occlusion borders
        assert np.median(err) < 1e-4 and np.mean(err < 2e-3) > 0.95
        # nothing is made up: a beam scan k has no return on stays (nearly always) empty
        assert np.mean(np.isfinite(v.ranges) & ~np.isfinite(scans[k].ranges)) < 0.02


def test_virtual_scan_hides_what_the_view_cannot_see() -> None:
    # a wall at x = 2 seen from the far side (x = 4, looking back) and from the view's side (x = 0)
    wall = World(polygon_segments(np.array([[2.0, -3.0], [2.1, -3.0], [2.1, 3.0], [2.0, 3.0]])))
    front = simulate_scan(wall, sensors.RPLIDAR_A2, SE2(0.0, 0.0, 0.0), None)
    back = simulate_scan(wall, sensors.RPLIDAR_A2, SE2(4.0, 0.0, math.pi), None)
    T_view = [SE2(4.0, 0.0, math.pi), SE2(4.0, 0.0, math.pi)]
    cfg = MultiViewConfig(min_views=1)
    # only the back face: culled, so the view sees nothing (and not the back face 10 cm too far)
    assert not np.isfinite(virtual_scan([back], T_view[:1], front, cfg).ranges).any()
    v = virtual_scan([back], T_view[:1], front, MultiViewConfig(min_views=1, backface_cull=False))
    ahead = np.abs(front.angles) < 0.5
    assert np.allclose(v.ranges[ahead] * np.cos(front.angles[ahead]), 2.1, atol=2e-3)
    v2 = virtual_scan([front, back], [SE2.identity(), T_view[0]], front, MultiViewConfig(min_views=1))
    assert np.allclose(v2.ranges[ahead], front.ranges[ahead], atol=1e-6)


def test_refinement_stays_at_the_truth_and_pulls_a_misplaced_scan_back(
    clean_views: tuple[list[LaserScan], list[SE2]],
) -> None:
    scans, T = clean_views
    fn = library_matcher("features")
    still = refine_to_others(scans, T, fn, MultiViewConfig(rounds=1))
    assert still.poses[0] == T[0] and still.rounds == 1 and still.failures == 0
    for est, truth in zip(still.poses, T, strict=True):
        d = truth.inverse() @ est
        assert d.translation_norm < 2e-3 and abs(d.theta) < math.radians(0.03)
    off = list(T)
    off[4] = T[4] @ SE2(0.06, -0.04, math.radians(1.5))
    back = refine_to_others(scans, off, fn, MultiViewConfig(rounds=2))
    d = T[4].inverse() @ back.poses[4]  # 7.2 cm / 1.5 deg off before; the others saw it there in round 1
    assert d.translation_norm < 0.01 and abs(d.theta) < math.radians(0.15)
    assert back.shifts_m[0] > 0.05 and len(back.ms) == 9 * back.rounds


def test_refinement_keeps_scan_zero_fixed(clean_views: tuple[list[LaserScan], list[SE2]]) -> None:
    scans, T = clean_views
    with pytest.raises(EvalError, match="scan 0"):
        refine_to_others(scans, [SE2(0.1, 0.0, 0.0), *T[1:]], library_matcher("features"))
    with pytest.raises(EvalError):
        refine_to_others(scans, T[:5], library_matcher("features"))


def test_trapezoid_reports_both_protocols() -> None:
    res = run_trapezoid(0, TrapezoidConfig(methods=("features",), refine=MultiViewConfig()))
    assert [r.protocol for r in res.rows] == [PAIRWISE, PAIRWISE]
    assert [(r.method, r.protocol) for r in res.refined] == [("features", VIRTUAL_SCAN)]
    pair, multi = res.rows[1], res.refined[0]
    assert res.refined_estimates["features"][0] == SE2.identity()
    assert multi.measured_edges == 10 and multi.total_ms > pair.total_ms > 0.0
    d = multi.as_dict()
    assert d["protocol"] == "virtual_scan" and {"method", "mean_rel_err", "max_rel_err"} <= set(d)
    # a second protocol, not a replacement: the pairwise rows are those of a run without it
    assert multi.mean_rel_err < 0.01 and multi.max_rel_err < 0.03
    plain = run_trapezoid(0, TrapezoidConfig(methods=("features",)))
    assert not plain.refined and plain.rows[1].mean_rel_err == pair.mean_rel_err
