"""A depth frame made ready for tracking: the pixel stride, the close-up voxel scale, the valid points along cached
rays, and the tracking source (voxel-averaged points with covariances) of :class:`lidarslam.depth3d.mapper.Mapper3D`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d.config import PreprocessConfig
from lidarslam.depth3d.registration import Prepared, Registration
from lidarslam.types.depth import DepthFrame, ray_directions

RayCache = dict[tuple[bytes, tuple[int, int], int], NDArray[np.float64]]


def frame_stride(frame: DepthFrame, config: PreprocessConfig) -> int:
    """The pixel stride: ``config.stride``, or (0) one that brings the frame near 256 pixels wide."""
    s = config.stride
    return s if s > 0 else max(1, round(frame.shape[1] / 256))


def voxel_scale(points: NDArray[np.float64], config: PreprocessConfig) -> float:
    """Voxel scale for close-up scenes: 1 from ``preprocess.scale_depth_m`` on, shrinking with the median depth
    (an object 25 cm away gets voxels 0.4 times the size), so a close-up keeps enough points.

    points: (N, 3) camera frame, metres; returns a factor in [0.1, 1].
    """
    if len(points) == 0:
        return 1.0
    return float(np.clip(np.median(points[:, 2]) / config.scale_depth_m, 0.1, 1.0))


def frame_points(frame: DepthFrame, config: PreprocessConfig, stride: int, rays: RayCache) -> NDArray[np.float64]:
    """The frame's valid points (N, 3), camera frame, metres, back-projected along per-pixel rays cached in
    ``rays`` (keyed by intrinsics, shape and stride; filled here)."""
    key = (frame.K.tobytes(), frame.shape, stride)
    cached = rays.get(key)
    if cached is None:
        cached = rays[key] = ray_directions(frame.K, frame.shape, stride)
    return frame.points(min_confidence=config.min_confidence, min_depth_m=config.min_depth_m,
                        max_depth_m=config.max_depth_m, stride=stride, rays=cached)


def tracking_source(frame: DepthFrame, config: PreprocessConfig, registration: Registration, rays: RayCache, *,
                    since_last_s: float | None) -> Prepared:
    """The tracking source: every ``track_stride``-th pixel of the strided grid (a 0.08 m voxel holds many
    pixels anyway), voxel-averaged, with covariances, in one native call for small_gicp.

    since_last_s: seconds since the previous frame (None for the first one); a frame further than
    ``dense_after_s`` from it, or a sparse source under ``2 * min_points`` (a close, flat view), takes the dense
    source (``dense_track_stride``, ``dense_voxel_m``).
    """
    c = config
    stride = frame_stride(frame, c)
    if since_last_s is None or since_last_s <= c.dense_after_s:
        pts = frame_points(frame, c, stride * max(1, c.track_stride), rays)
        source = registration.preprocess(pts, c.voxel_m * voxel_scale(pts, c), as_target=False)
        if len(source.points) >= 2 * c.min_points:  # else: a close, flat view; take the dense source
            return source
    pts = frame_points(frame, c, stride * max(1, c.dense_track_stride), rays)
    return registration.preprocess(pts, c.dense_voxel_m * voxel_scale(pts, c), as_target=False)
