"""The final refinement over every scan: scan-to-scan edges, cross-pass edges, the batch solve."""

from __future__ import annotations

import itertools
import math

import numpy as np

from lidarslam.geometry import SE2
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.slam2d import Slam2D, Slam2DConfig
from lidarslam.slam2d.config import RefineConfig
from lidarslam.slam2d.localmap import estimate_normals, scan_points, voxel_downsample
from lidarslam.slam2d.refine import ScanChain, cross_pass_edges, refine_scans


def _points(scan_index: int, scans: list) -> tuple[np.ndarray, np.ndarray]:
    pts = scan_points(scans[scan_index], 0.05, 40.0)
    return pts, pts[voxel_downsample(pts, 0.05)]


def test_scan_chain_edges_match_the_true_motion() -> None:
    rng = np.random.default_rng(11)
    path = worlds.office_path(60)
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, path, rng)
    chain = ScanChain(RefineConfig())
    for k, scan in enumerate(scans):
        # Every other pose 2 cm / 0.5° off the truth (a tracked pose), the edges start from there.
        assert scan.pose is not None
        guess = scan.pose @ SE2(0.02, -0.01, math.radians(0.5))
        full, thin = _points(k, scans)
        chain.add(k, guess if k % 2 else scan.pose, full, thin)
    # A few scans in a corridor-like stretch leave a direction free: their edges are rejected.
    assert len(chain.edges) >= 0.8 * (len(scans) - 1)
    for k, edge in chain.edges.items():
        a, b = scans[k - 1].pose, scans[k].pose
        assert a is not None and b is not None
        err = a.between(b).inverse() @ edge.T_i_j
        assert err.translation_norm < 0.02
        assert abs(err.theta) < math.radians(0.5)
        assert np.all(np.linalg.eigvalsh(edge.information) > 0)


def test_cross_pass_edges_tie_two_passes_to_the_truth() -> None:
    """Two passes over the same stretch, the second shifted 5 cm: the edges pull it back."""
    rng = np.random.default_rng(12)
    there = [SE2(x, 1.0, 0.0) for x in np.arange(1.0, 5.0, 0.4)]
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, there + there, rng)
    clouds = []
    for k in range(len(scans)):
        pts, _ = _points(k, scans)
        thin = pts[voxel_downsample(pts, 0.03)]
        normals, ok = estimate_normals(thin, 3)
        clouds.append((thin[ok], normals[ok]))
    offset = SE2(0.04, -0.03, 0.0)  # a shift: the same for every keyframe of the pass
    truth = [s.pose for s in scans]
    assert all(p is not None for p in truth)
    poses = [p if k < len(there) else p @ offset for k, p in enumerate(truth)]  # type: ignore[operator]
    cfg = RefineConfig(cross_min_gap=len(there) - 1, cross_stride=1)  # only the other pass
    edges = cross_pass_edges(poses, clouds, cfg)  # type: ignore[arg-type]
    assert edges
    assert all(abs(e.i - e.j) > cfg.cross_min_gap for e in edges)
    for e in edges:
        err = truth[e.i].between(truth[e.j]).inverse() @ e.T_i_j  # type: ignore[union-attr]
        assert err.translation_norm < 0.01
    # Solved with a chain inside each pass and nothing else between them, the second pass lands on the truth.
    chain = [
        type(edges[0])(k - 1, k, poses[k - 1].between(poses[k]), np.eye(3) * 1e4, "scan")
        for k in range(1, len(poses))
        if k != len(there)
    ]
    result = refine_scans(poses, list(range(len(poses))), [], chain, edges)
    # The first node is held where it is (on the truth); the second pass must follow it.
    before = max(p.between(t).translation_norm for p, t in zip(poses, truth, strict=True))  # type: ignore[arg-type]
    worst = max(p.between(t).translation_norm for p, t in zip(result.poses, truth, strict=True))  # type: ignore[arg-type]
    assert before > 0.04
    assert worst < 0.01


def test_refinement_keeps_closures_consistent_and_can_be_turned_off() -> None:
    rng = np.random.default_rng(7)
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(450), rng)[::2]
    runs = {}
    for enabled in (True, False):
        slam = Slam2D(Slam2DConfig.from_dict({"refine": {"enabled": enabled}}))
        for scan in scans:
            slam.add_scan(scan)
        slam.finish()
        runs[enabled] = slam
    on, off = runs[True], runs[False]
    m = on.metrics_dict()
    # Every step has a scan-to-scan edge, or joins two keyframe scans (the keyframe graph's edges hold it).
    keyframe_pairs = sum(1 for i, j in itertools.pairwise(on.keyframe_scan) if j == i + 1)
    assert m["refine"]["scan_edges"] + keyframe_pairs >= 0.9 * (len(scans) - 1)
    assert len(m["closure_checks"]) == m["closures_accepted"]
    assert all(c["consistent"] for c in m["closure_checks"])
    assert off.metrics_dict()["refine"] == {}
    # Keyframes follow their refined scans: the pose of a keyframe scan is its node.
    for k, i in enumerate(on.keyframe_scan):
        assert on.poses()[i].between(on.graph.poses[k]).translation_norm < 1e-9
    anchor = scans[0].pose
    assert anchor is not None

    def err(slam: Slam2D) -> float:
        est = [anchor @ p for p in slam.poses()]
        return float(np.mean([math.hypot(e.x - s.pose.x, e.y - s.pose.y) for e, s in zip(est, scans, strict=True)]))

    assert err(on) < 0.025
    # On this simulated lap the keyframe graph with its odometry edges is already at ~7 mm and the refinement
    # costs ~1 cm (17 mm); on the real logs it gains (mit-csail relations 3.3 -> 2.9 cm, radish edmonton
    # 0.24 -> 0.22 m, fhw 0.17 -> 0.15 m). It must not cost more than that here.
    assert err(on) < err(off) + 0.015
