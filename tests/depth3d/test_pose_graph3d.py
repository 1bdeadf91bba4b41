"""The GTSAM Pose3 graph: a loop edge pulls a drifted chain back onto the truth."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from lidarslam.depth3d.pose_graph import Edge, optimize_pose_graph, relative
from lidarslam.geometry.se3 import se3_matrix


def square(n: int = 8) -> list[np.ndarray]:
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        poses.append(se3_matrix(Rotation.from_euler("z", a).as_matrix(), [np.cos(a), np.sin(a), 0.0]))
    return poses


def test_loop_edge_removes_accumulated_drift() -> None:
    truth = square()
    sig = np.full(6, 0.01)
    drift = se3_matrix(Rotation.from_euler("z", 0.02).as_matrix(), [0.01, 0.0, 0.0])
    edges = [Edge(k, k + 1, relative(truth[k], truth[k + 1]) @ drift, sig) for k in range(len(truth) - 1)]
    chained = [truth[0]]
    for e in edges:
        chained.append(chained[-1] @ e.T_i_j)
    before = np.linalg.norm(chained[-1][:3, 3] - truth[-1][:3, 3])
    edges.append(Edge(0, len(truth) - 1, relative(truth[0], truth[-1]), sig * 0.1, loop=True))
    out = optimize_pose_graph(np.stack(chained), edges)
    after = np.linalg.norm(out[-1][:3, 3] - truth[-1][:3, 3])
    assert before > 0.1
    assert after < 0.3 * before
    np.testing.assert_allclose(out[0], truth[0], atol=1e-9)
