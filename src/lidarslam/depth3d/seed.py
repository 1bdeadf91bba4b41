"""The seed replica (Kazan, "Indoor SLAM using ICP and an iPhone"): every frame registered by Open3D
point-to-point ICP against the whole global map, the map filtered (statistical outlier removal) and
downsampled every ``filter_every`` frames.

Kept as the back end ``seed`` (:class:`SeedMapper3D`, which :func:`lidarslam.depth3d.mapper.make_mapper` makes for
``MapperConfig.mode == "seed"``) so the seed's method stays measurable beside ours. State is numpy only (the
service pickles the mapper).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d import cloud, keyframes
from lidarslam.depth3d.config import MapperConfig, PreprocessConfig, SeedConfig
from lidarslam.depth3d.keyframe import MapperStats
from lidarslam.depth3d.mapfile import SavedMap3D
from lidarslam.depth3d.mapper_base import DepthMapper
from lidarslam.depth3d.preprocess import frame_stride
from lidarslam.errors import ConfigError, DepthError
from lidarslam.geometry.se3 import transform_points_3d
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.types.depth import DepthFrame, ImuSamples


class SeedMapper3D(DepthMapper):
    """The seed replica as a mapper (see the module docstring): ``add_frame(frame) -> T_world_camera (4, 4)``.

    It keeps no keyframes, loops or graph of its own: its map is ``seed_map`` (M, 3), world frame, its poses
    ``seed_poses``; ``finish`` has nothing to refine, and there is no mesh or map file to save.
    """

    def __init__(self, config: MapperConfig, *, imu: ImuSamples | None = None) -> None:
        if config.mode != "seed":
            raise ConfigError(f"SeedMapper3D maps in mode 'seed', got '{config.mode}' (make_mapper picks the mapper)")
        super().__init__(config, imu)
        self.seed_map = np.zeros((0, 3))
        self.seed_poses: list[NDArray[np.float64]] = []
        self.keyframes = []
        self.edges = []
        self.loops = 0
        self.refined_edges = 0
        self.session = 0

    @classmethod
    def continuing(cls, saved: SavedMap3D, T_world_camera: NDArray[np.float64], config: MapperConfig, *,
                   imu: ImuSamples | None = None) -> SeedMapper3D:
        """The seed replica given a saved map to go on with (a session config asking for mode "seed"): it maps
        from its own origin as always (``T_world_camera`` is not read) and only carries the saved keyframes and
        their edges (re-expressed at the saved poses) into its stats and exports, as the mapper always did."""
        del T_world_camera
        mapper = cls(config, imu=imu)
        mapper.keyframes = [dataclasses.replace(kf) for kf in saved.keyframes]
        mapper.edges = keyframes.rebased_edges(list(saved.edges), mapper.keyframes)
        mapper.session = saved.sessions
        return mapper

    def __setstate__(self, state: dict[str, Any]) -> None:
        # a Mapper3D in mode "seed" from before this class (lidarslam.depth3d.mapper): its seed state only
        kept = ("config", "imu", "stamps", "frame_indices", "lost", "skipped", "seed_map", "seed_poses", "keyframes",
                "edges", "loops", "refined_edges", "session")
        self.__dict__.update({name: state[name] for name in kept if name in state})
        self.__dict__.setdefault("session", 0)

    def add_frame(self, frame: DepthFrame) -> NDArray[np.float64]:
        """Register the frame against the whole map from the last pose (the first frame defines the world), then
        add its points to the map (filtered every ``seed.filter_every`` frames)."""
        self._check_follows(frame)
        c = self.config
        pts = seed_frame_points(frame, c.preprocess, c.seed, frame_stride(frame, c.preprocess))
        if len(pts) < c.preprocess.min_points:
            self.skipped.append(f"frame {frame.index}: {len(pts)} valid points")
            T = self.seed_poses[-1] if self.seed_poses else np.eye(4)
            self._record(frame, T, lost=bool(self.seed_poses))
            return T
        T = seed_register(self.seed_map, pts, self.seed_poses[-1], c.seed, c.registration.max_iterations) \
            if self.seed_poses else np.eye(4)
        self.seed_map = seed_extend_map(self.seed_map, pts, T, c.seed,
                                        filter_now=len(self.seed_poses) % c.seed.filter_every == 0)
        self._record(frame, T, lost=False)
        return T

    def _record(self, frame: DepthFrame, T: NDArray[np.float64], *, lost: bool) -> None:
        self.seed_poses.append(T.copy())
        self.stamps.append(frame.stamp)
        self.frame_indices.append(frame.index)
        self.lost.append(lost)

    def finish(self) -> int:
        """Nothing to refine: 0."""
        return 0

    def saved_map(self) -> SavedMap3D:
        raise DepthError("no keyframes: no map to save (the seed mode keeps none)")

    def trajectory(self) -> Trajectory:
        """The pose of every frame given, at the frames' own stamps."""
        poses = np.stack(self.seed_poses) if self.seed_poses else np.zeros((0, 4, 4))
        return Trajectory(np.array(self.stamps, dtype=np.float64), poses)

    def stats(self) -> MapperStats:
        return MapperStats(len(self.stamps), len(self.keyframes), int(sum(self.lost)), len(self.skipped), 0,
                           self.loops, tuple(self.skipped), 0)

    def map_points(self, *, filtered: bool = True,
                   keyframe_poses: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """The seed map (M, 3) as it stands (filtered its own way; the arguments are not read)."""
        return self.seed_map.copy()

    def mesh(self) -> Any:
        raise DepthError("a TSDF mesh needs keyframes: run the default mode on at least one frame")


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
