"""A TSDF mesh (Curless & Levoy 1996, Open3D's uniform volume) fused from keyframe depth images."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d.config import MapConfig
from lidarslam.geometry.se3 import se3_inverse, transform_points_3d


class DepthKeyframe(Protocol):
    T_world_camera: NDArray[np.float64]
    points: NDArray[np.float64]
    depth: NDArray[np.float32]
    K: NDArray[np.float64]


def tsdf_mesh(keyframes: Sequence[DepthKeyframe], config: MapConfig, max_depth_m: float) -> Any:
    """An open3d TriangleMesh from the keyframes' depth (H, W) float32 metres at their poses T_world_camera.

    A uniform volume over the keyframe points' bounds (Open3D 0.20's ScalableTSDFVolume extracts nothing here);
    at most 256 voxels an edge, so a large map gets coarser voxels rather than gigabytes."""
    import open3d as o3d

    c = config
    pts = np.vstack([transform_points_3d(kf.T_world_camera, kf.points) for kf in keyframes])
    lo, hi = pts.min(axis=0) - 2 * c.tsdf_truncation_m, pts.max(axis=0) + 2 * c.tsdf_truncation_m
    length = float((hi - lo).max())
    resolution = int(min(256, max(16, np.ceil(length / c.tsdf_voxel_m))))
    volume = o3d.pipelines.integration.UniformTSDFVolume(
        length=length, resolution=resolution, sdf_trunc=max(c.tsdf_truncation_m, 3 * length / resolution),
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor, origin=lo.reshape(3, 1))
    for kf in keyframes:
        h, w = kf.depth.shape
        intr = o3d.camera.PinholeCameraIntrinsic(w, h, kf.K[0, 0], kf.K[1, 1], kf.K[0, 2], kf.K[1, 2])
        depth = o3d.geometry.Image(np.ascontiguousarray(kf.depth))  # type: ignore[call-overload]
        color = o3d.geometry.Image(np.zeros((h, w, 3), dtype=np.uint8))  # type: ignore[call-overload]
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            color, depth, depth_scale=1.0, depth_trunc=max_depth_m, convert_rgb_to_intensity=False)
        volume.integrate(rgbd, intr, se3_inverse(kf.T_world_camera))
    mesh = volume.extract_triangle_mesh()
    mesh.compute_vertex_normals()
    return mesh
