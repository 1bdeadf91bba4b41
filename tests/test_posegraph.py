"""The shared GTSAM graph pieces (posegraph.py): anchors hold the first pose, 2D and 3D graphs solve and read back."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import LidarSlamError
from lidarslam.geometry import SE2
from lidarslam.geometry.se3 import se3_matrix
from lidarslam.posegraph import (
    Anchor,
    Graph,
    LevenbergMarquardt,
    cauchy,
    diagonal_sigmas,
    gaussian_from_covariance,
    gaussian_from_information,
    huber,
    poses_2d,
    poses_3d,
)


def _triangle(anchor: Anchor, settings: LevenbergMarquardt | None) -> list[SE2]:
    """Three nodes, two consistent edges and one 10 cm off (Huber): the first node stays where it was."""
    start = [SE2(1.0, 2.0, 0.3), SE2(2.1, 2.4, 0.5), SE2(2.5, 3.2, 1.4)]
    graph = Graph(start)
    graph.hold(0, anchor)
    noise = gaussian_from_information(np.diag([1e4, 1e4, 1e5]))
    graph.between(0, 1, SE2(1.0, 0.0, 0.2), noise)
    graph.between(1, 2, SE2(1.0, 0.0, 0.9), gaussian_from_covariance(np.diag([1e-4, 1e-4, 1e-5])))
    graph.between(0, 2, SE2(1.0, 0.0, 0.2) @ SE2(1.1, 0.0, 0.9), huber(noise, 1.345))
    return poses_2d(graph.solve(settings), range(3))


@pytest.mark.parametrize("anchor", list(Anchor))
def test_each_anchor_holds_the_first_pose_of_a_2d_graph(anchor: Anchor) -> None:
    settings = LevenbergMarquardt(max_iterations=50, relative_error_tol=1e-8, absolute_error_tol=1e-8)
    first, second, _ = _triangle(anchor, settings)
    assert math.hypot(first.x - 1.0, first.y - 2.0) < 1e-6 and abs(first.theta - 0.3) < 1e-6
    rel = first.between(second)
    assert abs(rel.x - 1.0) < 0.05 and abs(rel.theta - 0.2) < 0.01


def test_default_settings_solve_too() -> None:
    assert len(_triangle(Anchor.EQUALITY, None)) == 3


def test_a_3d_chain_closes_on_its_loop_edge() -> None:
    def pose(a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        return se3_matrix(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [math.cos(a), math.sin(a), 0.0])

    truth = [pose(2 * math.pi * k / 6) for k in range(6)]
    start = np.stack([T @ se3_matrix(np.eye(3), [0.02 * k, 0.0, 0.0]) for k, T in enumerate(truth)])
    graph = Graph(start)
    graph.hold(0, Anchor.CONSTRAINED_PRIOR)
    odo = diagonal_sigmas(np.full(6, 0.01))
    for k in range(5):
        graph.between(k, k + 1, np.linalg.inv(truth[k]) @ truth[k + 1], odo)
    graph.between(0, 5, np.linalg.inv(truth[0]) @ truth[5], cauchy(odo, 1.0))
    out = poses_3d(graph.solve(LevenbergMarquardt(max_iterations=20)), range(6))
    assert out.shape == (6, 4, 4)
    np.testing.assert_allclose(out[0], start[0], atol=1e-9)
    np.testing.assert_allclose(out, np.stack(truth), atol=1e-6)


def test_a_tight_prior_is_2d_only() -> None:
    graph = Graph(np.eye(4)[None])
    with pytest.raises(LidarSlamError, match="2D"):
        graph.hold(0, Anchor.TIGHT_PRIOR)
