"""The final refinement: a pose graph over every scan, solved once after the last keyframe.

The keyframe graph gives the shape of the run (tracking, loop closures); scans between keyframes
only follow their keyframe. The refinement adds what that graph does not see:

- a *scan-to-scan* edge from every scan to its predecessor, found online while the run goes by
  point-to-line registration of the scan against its predecessor's full-resolution returns (normals
  over a short beam window), starting from the tracked relative pose;
- *cross-pass* edges from every keyframe to a map of the keyframes of other passes around it in the
  optimised graph (neighbours in space, more than ``cross_min_gap`` keyframes apart, never itself);
- the keyframe graph's own edges (tracking and closures) between the keyframes' scans.

One batch solve over all scans then gives every scan its pose (Cartographer's scan-to-submap and
global constraints, here with the scans themselves as nodes). Information comes from each match's
Gauss-Newton Hessian scaled by its residual variance, with floors (matchers are overconfident).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from lidarslam.geometry import SE2
from lidarslam.slam2d.config import RefineConfig
from lidarslam.slam2d.graph import Edge, PoseGraph, information_from_covariance
from lidarslam.slam2d.localmap import PointMap, estimate_normals, register_points, voxel_downsample

FloatArray = NDArray[np.float64]


@dataclass
class ScanChain:
    """Scan-to-scan edges collected online. Holds only the previous scan's map, so it pickles small.

    ``edges`` maps the index of a scan (in the order of used scans) to its edge from the scan before it.
    """

    config: RefineConfig
    edges: dict[int, Edge] = field(default_factory=dict)
    rejected: int = 0
    _prev: tuple[int, SE2, PointMap] | None = None

    def add(self, index: int, T_world_scan: SE2, points: FloatArray, thin: FloatArray) -> None:
        """Register scan ``index`` (full ``points`` and ``thin`` points, (N, 2) base frame) to the previous one."""
        cfg = self.config
        prev = self._prev
        if cfg.scan_voxel_m > 0.0:
            thin = thin[voxel_downsample(thin, cfg.scan_voxel_m)]
        if prev is not None and prev[0] == index - 1 and thin.shape[0] >= 20 and prev[2].size >= 20:
            T_prev_cur = prev[1].between(T_world_scan)
            match = register_points(
                prev[2],
                thin,
                T_prev_cur,
                max_correspondence_m=cfg.max_correspondence_m,
                min_correspondence_m=cfg.min_correspondence_m,
                iterations=cfg.iterations,
                requery_m=cfg.requery_m,
                requery_rad=cfg.requery_rad,
            )
            shift = match.T_ref_cur.between(T_prev_cur)
            if match.score >= cfg.min_score and shift.translation_norm <= cfg.max_shift_m and not match.degenerate:
                info = information_from_covariance(match.covariance, cfg.sigma_floor_xy_m, cfg.sigma_floor_theta_rad)
                self.edges[index] = Edge(index - 1, index, match.T_ref_cur, info, "scan")
            else:
                self.rejected += 1
        normals, ok = estimate_normals(points, cfg.normal_window)
        self._prev = (index, T_world_scan, PointMap(points[ok], normals[ok]))


def cross_pass_edges(
    poses: list[SE2], clouds: list[tuple[FloatArray, FloatArray]], config: RefineConfig
) -> list[Edge]:
    """Edges from every keyframe to the keyframes of other passes near it (keyframe indices).

    ``poses``: the optimised keyframe poses; ``clouds[k]``: (points, normals) of keyframe k in its frame.
    Each keyframe is registered against the merged map of up to ``cross_neighbours`` keyframes within
    ``cross_radius_m`` that are more than ``cross_min_gap`` keyframes away; the fitted pose becomes one
    edge to each of them, their information shared between them, with a Huber kernel.
    """
    cfg = config
    if len(poses) <= cfg.cross_min_gap + 1:
        return []
    xy = np.array([[p.x, p.y] for p in poses])
    tree = cKDTree(xy)
    edges: list[Edge] = []
    for k in range(0, len(poses), max(1, cfg.cross_stride)):
        near = np.array(sorted(tree.query_ball_point(xy[k], cfg.cross_radius_m)), dtype=np.intp)
        near = near[np.abs(near - k) > cfg.cross_min_gap]
        dist = np.hypot(*(xy[near] - xy[k]).T)
        others = [int(j) for j in near[np.argsort(dist, kind="stable")][: cfg.cross_neighbours]]
        if len(others) < 2:
            continue
        submap = PointMap.merge([(poses[j], *clouds[j]) for j in others], cfg.cross_map_voxel_m)
        match = register_points(
            submap,
            clouds[k][0],
            poses[k],
            max_correspondence_m=cfg.max_correspondence_m,
            min_correspondence_m=cfg.min_correspondence_m,
            iterations=cfg.iterations,
            requery_m=cfg.requery_m,
            requery_rad=cfg.requery_rad,
        )
        if match.score < cfg.cross_min_score or match.degenerate:
            continue
        if match.T_ref_cur.between(poses[k]).translation_norm > cfg.cross_max_shift_m:
            continue
        info = information_from_covariance(match.covariance, cfg.cross_floor_xy_m, cfg.cross_floor_theta_rad)
        info = info / len(others)
        edges.extend(Edge(j, k, poses[j].between(match.T_ref_cur), info, "cross", cfg.huber_k) for j in others)
    return edges


@dataclass(frozen=True)
class RefineResult:
    """Refined world poses of every used scan, and what went into the solve."""

    poses: list[SE2]
    scan_edges: int
    cross_edges: int
    keyframe_edges: int
    max_chi2: float
    loop_chi2: list[float]  # chi² of every loop-closure edge (keyframe graph order) at the refined poses


def refine_scans(
    scan_poses: list[SE2],
    keyframe_scans: list[int],
    keyframe_edges: list[Edge],
    scan_edges: list[Edge],
    cross: list[Edge],
    unlinked: Iterable[int] = (),
) -> RefineResult:
    """One batch solve over every scan.

    ``scan_poses``: current world pose of every used scan (the initial values); ``keyframe_scans[k]``:
    the scan index of keyframe k; ``keyframe_edges`` and ``cross`` are in keyframe indices, ``scan_edges``
    in scan indices (kind "scan": scan-to-scan; "tracked": a keyframe's scan to a scan tracked from it).
    A scan with no scan-to-scan edge stays tied to its predecessor by the tracked step, loosely, unless it is
    ``unlinked`` (a saved map's keyframe, the first scan of a run continuing it: not tracked from the one before).
    """
    graph = PoseGraph(poses=list(scan_poses))
    # Two consecutive keyframe scans are already joined by the keyframe graph's edge (a scan-to-map match,
    # and the odometry): their scan-to-scan edge would count the same step twice, less precisely.
    kf_pairs = {j for i, j in itertools.pairwise(keyframe_scans) if j == i + 1}
    scan_edges = [e for e in scan_edges if not (e.kind == "scan" and e.j in kf_pairs)]
    for e in scan_edges:
        graph.add_edge(e)
    linked = {e.j for e in scan_edges if e.kind == "scan"} | kf_pairs | set(unlinked)
    # A scan without its scan-to-scan edge keeps its tracked pose relative to its predecessor, loosely.
    loose = np.linalg.inv(np.diag([0.05**2, 0.05**2, 0.02**2]))
    for i in range(1, len(scan_poses)):
        if i not in linked:
            graph.add_edge(Edge(i - 1, i, scan_poses[i - 1].between(scan_poses[i]), loose, "tracked"))
    for e in [*keyframe_edges, *cross]:
        graph.add_edge(Edge(keyframe_scans[e.i], keyframe_scans[e.j], e.T_i_j, e.information, e.kind, e.robust_k))
    graph.optimize()
    worst = max((graph.chi2(e) for e in graph.edges), default=0.0)
    loop_chi2 = [graph.chi2(e) for e in graph.edges if e.kind == "loop"]
    n_scan = sum(1 for e in scan_edges if e.kind == "scan")
    return RefineResult(graph.poses, n_scan, len(cross), len(keyframe_edges), worst, loop_chi2)
