"""The keyframe bookkeeping of :class:`lidarslam.depth3d.mapper.Mapper3D`: when a frame becomes a keyframe, what a
keyframe keeps, the odometry edges between consecutive keyframes, the queue of loop candidates verified one a
frame, and the pose graph optimisation that moves the keyframes (GTSAM, :mod:`lidarslam.depth3d.pose_graph`).

The records themselves (:class:`Keyframe`) are in :mod:`lidarslam.depth3d.keyframe`; the candidates and their
verification in :mod:`lidarslam.depth3d.loop_closure`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d import cloud
from lidarslam.depth3d.config import KeyframeConfig, LoopConfig, MapConfig, PreprocessConfig
from lidarslam.depth3d.keyframe import Keyframe
from lidarslam.depth3d.loop_closure import LoopVerifier, loop_candidates
from lidarslam.depth3d.pose_graph import Edge, optimize_pose_graph
from lidarslam.depth3d.preprocess import voxel_scale
from lidarslam.depth3d.registration import orthonormalized
from lidarslam.geometry.se3 import rotation_angle, se3_inverse, transform_points_3d
from lidarslam.types.depth import DepthFrame


def is_keyframe(config: KeyframeConfig, T_world_keyframe: NDArray[np.float64], T: NDArray[np.float64]) -> bool:
    """Whether the pose T (4, 4) moved ``translation_m`` or turned ``rotation_deg`` from the last keyframe's."""
    c = config
    delta = se3_inverse(T_world_keyframe) @ T
    return bool(np.linalg.norm(delta[:3, 3]) >= c.translation_m
                or np.degrees(rotation_angle(delta[:3, :3])) >= c.rotation_deg)


def new_keyframe(frame: DepthFrame, T: NDArray[np.float64], dense: NDArray[np.float64], stride: int, *,
                 preprocess: PreprocessConfig, keyframes: KeyframeConfig, map_config: MapConfig,
                 session: int = 0) -> Keyframe:
    """The keyframe of ``frame`` at T_world_camera ``T`` (4, 4): its valid points ``dense`` (N, 3, camera frame,
    metres, on the ``stride`` grid) downsampled for tracking (``target_voxel_m``) and for the map (``voxel_m``),
    both times the close-up scale, and the strided depth (invalid pixels 0) with its intrinsics for the TSDF;
    ``session``: the capture's number in the map."""
    c = preprocess
    mask = frame.valid_mask(min_confidence=c.min_confidence, min_depth_m=c.min_depth_m,
                            max_depth_m=c.max_depth_m, stride=stride)
    depth = np.where(mask, frame.depth[::stride, ::stride], 0.0).astype(np.float32)
    K = frame.K.copy()
    K[:2, :] /= stride
    scale = voxel_scale(dense, c)
    return Keyframe(frame.index, frame.stamp, orthonormalized(T),
                    cloud.voxel_downsample(dense, keyframes.target_voxel_m * scale),
                    cloud.voxel_downsample(dense, map_config.voxel_m * scale), depth, K, scale, session)


def odometry_edge(config: LoopConfig, i: int, j: int, T_i: NDArray[np.float64], T_j: NDArray[np.float64]) -> Edge:
    """The pose graph edge from keyframe i to j: T_i_j with ``odometry_sigma_rad`` / ``odometry_sigma_m``."""
    c = config
    sig = np.array([c.odometry_sigma_rad] * 3 + [c.odometry_sigma_m] * 3)
    return Edge(i, j, se3_inverse(T_i) @ T_j, sig)


def session_edge(config: LoopConfig, j: int, k: int, T_j: NDArray[np.float64], T_k: NDArray[np.float64]) -> Edge:
    """The edge joining a new session's first keyframe k to the saved keyframe j it was registered against: a
    loop edge (``loop_sigma_rad`` / ``loop_sigma_m``, robust), as the registration of two views of one place is."""
    c = config
    return Edge(j, k, se3_inverse(T_j) @ T_k, np.array([c.loop_sigma_rad] * 3 + [c.loop_sigma_m] * 3), loop=True)


def nearest_keyframe(keyframes: list[Keyframe], T: NDArray[np.float64]) -> int:
    """The index of the keyframe whose camera centre is nearest the pose T (4, 4) (the first of equals)."""
    centres = np.array([kf.T_world_camera[:3, 3] for kf in keyframes])
    return int(np.argmin(np.linalg.norm(centres - T[:3, 3], axis=1)))


def rebased_edges(edges: list[Edge], keyframes: list[Keyframe]) -> list[Edge]:
    """The edges with their T_i_j taken from the keyframes' poses (sigmas and kinds kept): a saved map's graph
    holding its saved shape, which the final refinement (:mod:`lidarslam.depth3d.refine`) moved off the edges."""
    return [Edge(e.i, e.j, orthonormalized(se3_inverse(keyframes[e.i].T_world_camera) @ keyframes[e.j].T_world_camera),
                 e.sigmas, e.loop) for e in edges]


def global_map(keyframes: list[Keyframe], poses: NDArray[np.float64], config: MapConfig, *,
               filtered: bool = True) -> NDArray[np.float64]:
    """The global map (M, 3) metres: the keyframes' map points at ``poses`` (K, 4, 4) T_world_camera, averaged per
    voxel, then statistical and radius outlier removal (``filtered``)."""
    c = config
    pts = np.vstack([transform_points_3d(T, kf.map_points) for T, kf in zip(poses, keyframes, strict=True)])
    pts = cloud.voxel_downsample(pts, c.voxel_m)
    if filtered:  # statistical, then radius outlier removal, from one neighbour query
        pts = cloud.outlier_filtered(pts, neighbors=c.sor_neighbors, std_ratio=c.sor_std_ratio, radius_m=c.radius_m,
                                     min_neighbors=c.radius_min_neighbors)
    return pts


def queue_loop_candidates(queue: list[tuple[int, int]], keyframes: list[Keyframe], config: LoopConfig) -> None:
    """Append the newest keyframe's candidates (k, j) to ``queue`` (in place); the newest ``loop.max_queued`` are
    kept, so a burst of keyframes cannot pile up work."""
    queue.extend(loop_candidates(keyframes, config))
    del queue[: max(0, len(queue) - config.max_queued)]


def verify_next_loop(queue: list[tuple[int, int]], keyframes: list[Keyframe],
                     verifier: LoopVerifier) -> tuple[Edge | None, list[tuple[int, int]]]:
    """Verify the oldest queued candidate (popped from ``queue``): (its loop edge or None, the queue left). An
    accepted loop drops the other candidates of its new keyframe (one loop edge per keyframe)."""
    k, j = queue.pop(0)
    edge = verifier.verify(keyframes, k, j)
    if edge is None:
        return None, queue
    return edge, [(kk, jj) for kk, jj in queue if kk != k]


def optimize_keyframes(keyframes: list[Keyframe], edges: list[Edge]) -> None:
    """Optimise the pose graph of the keyframes' poses and ``edges``; moves every keyframe to its optimised pose."""
    poses = np.stack([kf.T_world_camera for kf in keyframes])
    optimised = optimize_pose_graph(poses, edges)
    for kf, T in zip(keyframes, optimised, strict=True):
        kf.T_world_camera = orthonormalized(T)
