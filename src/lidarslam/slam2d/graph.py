"""The pose graph of the keyframes, optimised with GTSAM.

Nodes are keyframe poses ``T_world_kf``; edges are relative poses ``T_i_j`` with a (3, 3) information
matrix of (x, y, theta) in frame i, GTSAM's Pose2 tangent order. Sequential edges come from the front
end; loop-closure edges carry a Huber kernel. The graph keeps its state in numpy and python lists and
builds GTSAM objects (with :mod:`lidarslam.posegraph`) only to optimise, so it pickles and replays exactly.
Between loop closures the graph is a chain whose optimum is the chain itself, so nodes are placed by
composition and the batch Levenberg-Marquardt solve runs only after a closure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import SlamError
from lidarslam.geometry import SE2
from lidarslam.posegraph import (
    Anchor,
    Graph,
    LevenbergMarquardt,
    between_factor,
    gaussian_from_information,
    huber,
    poses_2d,
)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Edge:
    """A relative-pose constraint ``T_i_j`` between keyframes i and j.

    kind: "sequential", "odometry", "loop", or "session" (a continued map's first new keyframe to the saved map).
    """

    i: int
    j: int
    T_i_j: SE2
    information: FloatArray
    kind: str = "sequential"
    robust_k: float = 0.0


def information_from_covariance(cov: FloatArray, floor_xy_m: float, floor_theta_rad: float) -> FloatArray:
    """Information (3, 3) of a covariance with its diagonal floored (matchers are overconfident)."""
    c = 0.5 * (np.asarray(cov, dtype=np.float64) + np.asarray(cov, dtype=np.float64).T)
    c = c + np.diag([floor_xy_m**2, floor_xy_m**2, floor_theta_rad**2])
    return np.asarray(np.linalg.inv(c), dtype=np.float64)


def edge_error(T_i: SE2, T_j: SE2, edge: Edge) -> FloatArray:
    """(x, y, theta) error of ``edge`` at the given node poses: ``inv(T_i_j) · inv(T_i) · T_j``."""
    e = edge.T_i_j.inverse() @ T_i.between(T_j)
    return e.as_vector()


@dataclass
class PoseGraph:
    """Keyframe poses and the constraints between them."""

    poses: list[SE2] = field(default_factory=list)
    edges: list[Edge] = field(default_factory=list)
    optimizations: int = 0
    optimize_time_s: float = 0.0
    # GTSAM's factor of each edge, built once (id(edge) -> (edge, factor)); not pickled
    _factors: dict[int, tuple[Edge, Any]] = field(default_factory=dict, repr=False)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_factors"] = {}
        return state

    def _factor(self, e: Edge) -> Any:
        cached = self._factors.get(id(e))
        if cached is not None and cached[0] is e:
            return cached[1]
        noise = gaussian_from_information(e.information)
        if e.robust_k > 0.0:
            noise = huber(noise, e.robust_k)
        factor = between_factor(e.i, e.j, e.T_i_j, noise)
        self._factors[id(e)] = (e, factor)
        return factor

    @property
    def size(self) -> int:
        return len(self.poses)

    def add_node(self, T_world_kf: SE2) -> int:
        self.poses.append(T_world_kf)
        return len(self.poses) - 1

    def add_edge(self, edge: Edge) -> None:
        if not (0 <= edge.i < self.size and 0 <= edge.j < self.size) or edge.i == edge.j:
            raise SlamError(f"graph edge ({edge.i}, {edge.j}) refers to a missing node (graph has {self.size})")
        self.edges.append(edge)

    def remove_edge(self, edge: Edge) -> None:
        self.edges = [e for e in self.edges if e is not edge]

    def chi2(self, edge: Edge) -> float:
        e = edge_error(self.poses[edge.i], self.poses[edge.j], edge)
        return float(e @ edge.information @ e)

    def chi2_many(self, edges: list[Edge]) -> FloatArray:
        """:meth:`chi2` of each of ``edges`` at once (M,)."""
        if not edges:
            return np.zeros(0)
        P = np.array([(p.x, p.y, p.theta) for p in self.poses])
        i = np.array([e.i for e in edges])
        j = np.array([e.j for e in edges])
        Z = np.array([(e.T_i_j.x, e.T_i_j.y, e.T_i_j.theta) for e in edges])
        info = np.stack([e.information for e in edges])
        # the relative pose inv(T_i) T_j, then inv(T_i_j) applied to it
        c, s = np.cos(P[i, 2]), np.sin(P[i, 2])
        dx, dy = P[j, 0] - P[i, 0], P[j, 1] - P[i, 1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        cz, sz = np.cos(Z[:, 2]), np.sin(Z[:, 2])
        ex, ey = cz * (lx - Z[:, 0]) + sz * (ly - Z[:, 1]), -sz * (lx - Z[:, 0]) + cz * (ly - Z[:, 1])
        gap = P[j, 2] - P[i, 2] - Z[:, 2]
        e = np.column_stack([ex, ey, np.arctan2(np.sin(gap), np.cos(gap))])
        return np.asarray(np.einsum("mi,mij,mj->m", e, info, e), dtype=np.float64)

    def optimize(self, max_iterations: int = 50) -> None:
        """Batch Levenberg-Marquardt over every node and edge, the first node held fixed."""
        import time

        start = time.perf_counter()
        graph = Graph(self.poses)
        graph.hold(0, Anchor.TIGHT_PRIOR)
        for e in self.edges:
            graph.add(self._factor(e))
        if len(self._factors) > 2 * len(self.edges) + 64:  # edges removed or replaced since
            live = {id(e) for e in self.edges}
            self._factors = {k: v for k, v in self._factors.items() if k in live}
        settings = LevenbergMarquardt(max_iterations=max_iterations, relative_error_tol=1e-6, absolute_error_tol=1e-6)
        out = poses_2d(graph.solve(settings), range(len(self.poses)))
        if not all(math.isfinite(p.x) and math.isfinite(p.y) for p in out):
            raise SlamError("pose graph optimisation diverged (non-finite poses)")
        self.poses = out
        self.optimizations += 1
        self.optimize_time_s += time.perf_counter() - start
