"""A GTSAM ``Pose3`` pose graph over keyframes: odometry edges, verified loop edges, robust loops.

State stays in numpy (picklable); the gtsam graph is built (with :mod:`lidarslam.posegraph`) on each call.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import DepthError
from lidarslam.geometry.se3 import se3_inverse
from lidarslam.posegraph import Anchor, Graph, LevenbergMarquardt, diagonal_sigmas, huber, poses_3d


@dataclass(frozen=True)
class Edge:
    """T_i_j: pose of node j in node i's frame; sigmas (6,) rotation rad then translation m."""

    i: int
    j: int
    T_i_j: NDArray[np.float64]
    sigmas: NDArray[np.float64]
    loop: bool = False


def optimize_pose_graph(poses: NDArray[np.float64], edges: list[Edge], *, huber_k: float = 1.345,
                        iterations: int = 50) -> NDArray[np.float64]:
    """Optimise (N, 4, 4) node poses T_world_node under the edges (node 0 fixed); Levenberg-Marquardt."""
    if len(poses) == 0:
        return poses
    factors = []
    for e in edges:
        if not (0 <= e.i < len(poses) and 0 <= e.j < len(poses)):
            raise DepthError(f"pose graph edge {e.i}->{e.j} names a node outside 0..{len(poses) - 1}")
        noise = diagonal_sigmas(np.asarray(e.sigmas, dtype=np.float64))
        if e.loop:
            noise = huber(noise, huber_k)
        factors.append((e.i, e.j, e.T_i_j, noise))
    return solve_between(poses, factors, iterations=iterations)


def solve_between(poses: NDArray[np.float64], factors: Sequence[tuple[int, int, NDArray[np.float64], Any]], *,
                  iterations: int) -> NDArray[np.float64]:
    """(N, 4, 4) poses after Levenberg-Marquardt over GTSAM between-factors ``(i, j, T_i_j, noise model)``,
    starting from ``poses``, node 0 held fixed."""
    graph = Graph(poses)
    graph.hold(0, Anchor.CONSTRAINED_PRIOR)
    for i, j, T_i_j, noise in factors:
        graph.between(i, j, T_i_j, noise)
    return poses_3d(graph.solve(LevenbergMarquardt(max_iterations=iterations)), range(len(poses)))


def relative(T_world_i: NDArray[np.float64], T_world_j: NDArray[np.float64]) -> NDArray[np.float64]:
    """T_i_j from two world poses."""
    return se3_inverse(T_world_i) @ T_world_j
