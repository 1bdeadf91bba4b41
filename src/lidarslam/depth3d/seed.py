"""The seed replica (Kazan, "Indoor SLAM using ICP and an iPhone"): every frame registered by Open3D
point-to-point ICP against the whole global map, the map filtered (statistical outlier removal) and
downsampled every ``filter_every`` frames.

Kept as the back end ``seed`` of :class:`lidarslam.depth3d.mapper.Mapper3D` so the seed's method stays
measurable beside ours. State is numpy only (the mapper pickles it).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d import cloud
from lidarslam.depth3d.config import PreprocessConfig, SeedConfig
from lidarslam.geometry.se3 import transform_points_3d
from lidarslam.types.depth import DepthFrame


def seed_frame_points(frame: DepthFrame, preprocess: PreprocessConfig, seed: SeedConfig,
                      stride: int) -> NDArray[np.float64]:
    """The frame's valid points (N, 3), camera frame, metres, voxel-averaged at the seed's map voxel."""
    p = preprocess
    pts = frame.points(min_confidence=p.min_confidence, min_depth_m=p.min_depth_m, max_depth_m=p.max_depth_m,
                       stride=stride)
    return cloud.voxel_downsample(pts, seed.map_voxel_m)


def seed_register(seed_map: NDArray[np.float64], points: NDArray[np.float64], T_init: NDArray[np.float64],
                  seed: SeedConfig, max_iterations: int) -> NDArray[np.float64]:
    """T_world_camera (4, 4): Open3D point-to-point ICP of ``points`` (N, 3) onto the map (M, 3), from T_init."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(seed_map))
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    res = reg.registration_icp(source, target, seed.max_correspondence_m, T_init,
                               reg.TransformationEstimationPointToPoint(),
                               reg.ICPConvergenceCriteria(max_iteration=max_iterations))
    return np.array(res.transformation)


def seed_extend_map(seed_map: NDArray[np.float64], points: NDArray[np.float64], T_world_camera: NDArray[np.float64],
                    seed: SeedConfig, *, filter_now: bool) -> NDArray[np.float64]:
    """The map (M', 3) with the frame's points added at T_world_camera; with ``filter_now`` statistical outlier
    removal and voxel downsampling of the whole map (the seed's periodic clean-up)."""
    import open3d as o3d

    out = np.vstack([seed_map, transform_points_3d(T_world_camera, points)])
    if filter_now:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(out))
        pcd, _ = pcd.remove_statistical_outlier(seed.sor_neighbors, seed.sor_std_ratio)
        pcd = pcd.voxel_down_sample(seed.map_voxel_m)
        out = np.asarray(pcd.points).copy()
    return out
