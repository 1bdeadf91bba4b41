"""The pose graph over all overlapping pairs (experiments/pairgraph.py) and the trapezoid's pose-graph protocol."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import EvalError
from lidarslam.experiments.pairgraph import PoseGraphConfig, overlap_fraction, refine_by_pose_graph
from lidarslam.experiments.trapezoid import PAIRWISE, POSE_GRAPH, TrapezoidConfig, run_trapezoid
from lidarslam.geometry import SE2
from lidarslam.scan2d.matcher import library_matcher
from lidarslam.sim import sensors, simulate_scan, worlds
from lidarslam.types.scan import LaserScan


@pytest.fixture(scope="module")
def clean_views() -> tuple[list[LaserScan], list[SE2]]:
    """Ten noise-free RPLIDAR scans of the platform and their exact T_0_k (laser frames, scan 0's)."""
    poses = worlds.trapezoid_viewpoints(10, np.random.default_rng(3))
    scans = [simulate_scan(worlds.trapezoid_platform(), sensors.RPLIDAR_A2, p, None) for p in poses]
    return scans, [poses[0].inverse() @ p for p in poses]


def _err(a: SE2, b: SE2) -> tuple[float, float]:
    d = a.inverse() @ b
    return d.translation_norm, abs(math.degrees(d.theta))


def test_an_oracle_graph_outvotes_one_wrong_estimate(clean_views: tuple[list[LaserScan], list[SE2]]) -> None:
    scans, T = clean_views
    truth = {id(s): t for s, t in zip(scans, T, strict=True)}

    def oracle(ref: LaserScan, cur: LaserScan, initial: SE2) -> SE2:  # every pair's exact relative pose
        return truth[id(ref)].inverse() @ truth[id(cur)]

    est = list(T)
    est[5] = T[5] @ SE2(0.05, 0.03, math.radians(1.0))  # a wrong pairwise estimate, as from a bad match
    res = refine_by_pose_graph(scans, est, oracle)
    assert res.poses[0] == T[0] and res.failures == 0
    assert len(res.pairs) + res.skipped == 45 and len(res.pairs) >= 20
    for a, b in zip(res.poses, T, strict=True):
        dt, dth = _err(a, b)
        assert dt < 1e-6 and dth < 1e-5


def test_noise_free_scans_stay_at_and_return_to_the_truth(clean_views: tuple[list[LaserScan], list[SE2]]) -> None:
    scans, T = clean_views
    fn = library_matcher("features")
    still = refine_by_pose_graph(scans, T, fn)
    assert max(_err(a, b)[0] for a, b in zip(still.poses, T, strict=True)) < 2e-3
    off = list(T)
    off[4] = T[4] @ SE2(0.06, -0.04, math.radians(1.5))
    back = refine_by_pose_graph(scans, off, fn)
    dt, dth = _err(back.poses[4], T[4])
    assert dt < 3e-3 and dth < 0.05


def test_overlap_and_an_unreached_scan(clean_views: tuple[list[LaserScan], list[SE2]]) -> None:
    scans, T = clean_views
    assert overlap_fraction(scans[1], scans[1], SE2.identity(), 0.01) == 1.0
    assert overlap_fraction(scans[1], scans[1], SE2(40.0, 0.0, 0.0), 0.1) == 0.0
    # scan 3 placed 40 m away overlaps nothing: no pair reaches it and it keeps its estimate
    far = list(T)
    far[3] = T[3] @ SE2(40.0, 0.0, 0.0)
    res = refine_by_pose_graph(scans, far, library_matcher("features"))
    assert all(3 not in p for p in res.pairs)
    assert _err(res.poses[3], far[3])[0] < 1e-6
    with pytest.raises(EvalError, match="scan 0"):
        refine_by_pose_graph(scans, [SE2(0.1, 0.0, 0.0), *T[1:]], library_matcher("features"))
    with pytest.raises(EvalError):
        PoseGraphConfig(min_overlap=1.5)


def test_trapezoid_pose_graph_protocol() -> None:
    res = run_trapezoid(0, TrapezoidConfig(methods=("features",), refine=PoseGraphConfig()))
    assert [r.protocol for r in res.rows] == [PAIRWISE, PAIRWISE]
    assert [(r.method, r.protocol) for r in res.refined] == [("features", POSE_GRAPH)]
    assert res.refined[0].measured_edges == 10 and res.refined[0].total_ms > res.rows[1].total_ms
    assert res.refined[0].as_dict()["protocol"] == "pose_graph"
    assert res.refined[0].mean_rel_err < 0.01 and res.refined[0].max_rel_err < 0.03
