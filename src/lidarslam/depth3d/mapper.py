"""The 3D depth mapper: depth frames in, camera poses, a global map and a mesh out.

``Mapper3D.add_frame`` reads like KISS-ICP's loop (Vizzo et al. 2023): preprocess the frame, predict its
pose (gyro rotation, accelerometer or constant-velocity translation), register it against the local map of
recent keyframes, check the result, weigh it against the prediction by their information
(:mod:`lidarslam.depth3d.motion`), keep a keyframe now and then and close loops on it in a GTSAM pose graph.
``mode="seed"`` replays the seed pipeline instead
(Kazan, "Indoor SLAM using ICP and an iPhone": point-to-point ICP of every frame against the global map,
statistical outlier removal and downsampling of the map).

State is numpy and plain python only, so a mapper pickles and the copy continues to the identical result;
small_gicp/Open3D handles are rebuilt lazily. The device poses of the frames are never read.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d import cloud
from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.frame import DepthFrame, ImuSamples, ray_directions
from lidarslam.depth3d.motion import (
    InertialStep,
    fuse_with_prior,
    inertial_step,
    prior_information,
    se3_exp,
    se3_log,
)
from lidarslam.depth3d.pose_graph import Edge, optimize_pose_graph
from lidarslam.depth3d.registration import (
    Prepared,
    Registration,
    RegistrationResult,
    make_registration,
    orthonormalized,
)
from lidarslam.errors import DepthError
from lidarslam.geometry.se3 import rotation_angle, se3_inverse, transform_points_3d
from lidarslam.geometry.trajectory import Trajectory


@dataclass(eq=False)
class Keyframe:
    """A keyframe: its frame, tracking points (camera frame), map points (camera frame), depth for the TSDF."""

    frame_index: int
    stamp: float
    T_world_camera: NDArray[np.float64]
    points: NDArray[np.float64]
    map_points: NDArray[np.float64]
    depth: NDArray[np.float32]
    K: NDArray[np.float64]
    scale: float = 1.0


@dataclass(frozen=True)
class MapperStats:
    frames: int
    keyframes: int
    lost_frames: int
    skipped_frames: int
    relocalized_frames: int
    loop_closures: int
    skipped: tuple[str, ...] = ()


@dataclass(eq=False)
class _Native:
    """Handles rebuilt on demand, never pickled."""

    registration: Registration | None = None
    local_map: Prepared | None = None
    local_map_key: tuple[int, ...] = ()
    rays: dict[tuple[bytes, tuple[int, int], int], NDArray[np.float64]] = field(default_factory=dict)
    keyframe_clouds: dict[int, Prepared] = field(default_factory=dict)  # camera frame, for loop checks
    extra: dict[str, Any] = field(default_factory=dict)


def is_rigid(T: NDArray[np.float64], tol: float = 1e-6) -> bool:
    """A finite 4x4 with an orthonormal, right-handed rotation (a failed solver can return neither)."""
    if not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=tol * 1e3) and abs(np.linalg.det(R) - 1.0) < tol * 1e3)


class Mapper3D:
    """Incremental 3D mapping of depth frames. ``add_frame(frame) -> T_world_camera (4, 4)``.

    imu: optional gyro samples for the rotation prior (the frames' device poses are never used).
    """

    def __init__(self, config: MapperConfig | None = None, *, imu: ImuSamples | None = None) -> None:
        self.config = config or MapperConfig()
        self.imu = imu
        self.stamps: list[float] = []
        self.frame_indices: list[int] = []
        self.anchors: list[int] = []  # keyframe each frame is expressed in
        self.T_anchor_frame: list[NDArray[np.float64]] = []
        self.lost: list[bool] = []
        self.relocalized = 0
        self.skipped: list[str] = []
        self.keyframes: list[Keyframe] = []
        self.edges: list[Edge] = []
        self.loops = 0
        self.velocity = np.zeros(6)
        self.v_world: NDArray[np.float64] | None = None  # inertial velocity (3,) m/s, world frame
        self.mean_force: NDArray[np.float64] | None = None  # running mean of the world-frame specific force
        self.seed_map = np.zeros((0, 3))
        self.seed_poses: list[NDArray[np.float64]] = []
        self._native = _Native()

    # -- pickling: drop the native handles ---------------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_native"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._native = _Native()

    # -- the main loop ----------------------------------------------------------------------------
    def add_frame(self, frame: DepthFrame) -> NDArray[np.float64]:
        """Track one frame and update the map; returns its estimated T_world_camera (4, 4)."""
        if self.stamps and frame.stamp <= self.stamps[-1]:
            raise DepthError(f"depth frame {frame.index}: stamp {frame.stamp} does not follow {self.stamps[-1]}")
        if self.config.mode == "seed":
            return self._add_frame_seed(frame)
        source = self._preprocess(frame)  # confidence and range filter, voxel downsample, covariances
        if len(source.points) < self.config.preprocess.min_points:  # too little to register: keep the prediction
            return self._skip(frame, f"frame {frame.index}: {len(source.points)} valid points")
        if not self.keyframes:  # the first frame defines the world
            self._record(frame, np.eye(4), lost=False)
            self._add_keyframe(frame, np.eye(4))
            return np.eye(4)
        T_pred, gyro, inertial = self._predict(frame.stamp)  # gyro rotation, inertial or constant velocity
        result = self._register_local(source, T_pred)  # frame to local map
        lost = False
        if not self._trusted(result, T_pred):  # lost: re-localise against more of the map
            retry = self._relocalize(source, T_pred)
            if retry is not None and self._trusted(retry, T_pred, relaxed=True):
                result = retry
                self.relocalized += 1
            else:
                lost = True
        # the registration weighed against the motion prior (gyro rotation, inertial translation)
        T = T_pred if lost else self._fuse_prior(result, T_pred, frame.stamp, gyro=gyro, accel=inertial is not None)
        if inertial is not None and not lost:
            self._update_inertial(inertial, T, T_pred, frame.stamp - self.stamps[self._last_tracked()])
        base = self._last_tracked()
        self._update_velocity(self._pose(base), T, frame.stamp - self.stamps[base], lost=lost)
        self._record(frame, T, lost=lost)
        if not lost and self._is_keyframe(T):
            self._add_keyframe(frame, T)
            self._close_loop()  # verified loop edge, pose graph, map rebuilt from optimised poses
        return T

    # -- steps ------------------------------------------------------------------------------------
    def _stride(self, frame: DepthFrame) -> int:
        s = self.config.preprocess.stride
        return s if s > 0 else max(1, round(frame.shape[1] / 256))

    def _scale(self, points: NDArray[np.float64]) -> float:
        """Voxel scale for close-up scenes: 1 from ``preprocess.scale_depth_m`` on, shrinking with the median depth
        (an object 25 cm away gets voxels 0.4 times the size), so a close-up keeps enough points."""
        if len(points) == 0:
            return 1.0
        return float(np.clip(np.median(points[:, 2]) / self.config.preprocess.scale_depth_m, 0.1, 1.0))

    def _points(self, frame: DepthFrame, stride: int) -> NDArray[np.float64]:
        """The frame's valid points (N, 3), camera frame, back-projected along cached per-pixel rays."""
        c = self.config.preprocess
        key = (frame.K.tobytes(), frame.shape, stride)
        rays = self._native.rays.get(key)
        if rays is None:
            rays = self._native.rays[key] = ray_directions(frame.K, frame.shape, stride)
        return frame.points(min_confidence=c.min_confidence, min_depth_m=c.min_depth_m, max_depth_m=c.max_depth_m,
                            stride=stride, rays=rays)

    def _preprocess(self, frame: DepthFrame) -> Prepared:
        """The tracking source: every ``track_stride``-th pixel of the strided grid (a 0.08 m voxel holds many
        pixels anyway), voxel-averaged, with covariances, in one native call for small_gicp."""
        c = self.config.preprocess
        reg = self._registration()
        if not self.stamps or frame.stamp - self.stamps[-1] <= c.dense_after_s:
            pts = self._points(frame, self._stride(frame) * max(1, c.track_stride))
            source = reg.preprocess(pts, c.voxel_m * self._scale(pts), as_target=False)
            if len(source.points) >= 2 * c.min_points:  # else: a close, flat view; take the dense source
                return source
        pts = self._points(frame, self._stride(frame) * max(1, c.dense_track_stride))
        return reg.preprocess(pts, c.dense_voxel_m * self._scale(pts), as_target=False)

    def _pose(self, k: int) -> NDArray[np.float64]:
        return self.keyframes[self.anchors[k]].T_world_camera @ self.T_anchor_frame[k]

    def _last_tracked(self) -> int:
        base = len(self.stamps) - 1
        while base > 0 and self.lost[base]:
            base -= 1
        return base

    def _predict(self, stamp: float) -> tuple[NDArray[np.float64], bool, InertialStep | None]:
        """Coast from the last tracked frame with the averaged velocity, the gyro's rotation and, with
        ``use_accel``, the accelerometer's displacement; returns T_world_camera (4, 4), whether the rotation
        came from the gyro, and the inertial step (None without one)."""
        c = self.config.motion
        base = self._last_tracked()
        dt = stamp - self.stamps[base]
        velocity = self.velocity if dt <= c.max_coast_s else np.zeros(6)
        T_step = se3_exp(c.damping * velocity * dt)
        gyro = False
        if c.use_gyro and self.imu is not None:
            R = self.imu.rotation_between(self.stamps[base], stamp)
            if R is not None:
                T_step[:3, :3] = R
                gyro = True
        T_base = self._pose(base)
        T_pred = orthonormalized(T_base @ T_step)
        inertial = None
        if c.use_accel and self.imu is not None and dt <= c.max_coast_s:
            v0 = self.v_world if self.v_world is not None else T_base[:3, :3] @ velocity[3:]
            inertial = inertial_step(self.imu, self.stamps[base], stamp, T_base[:3, :3], v0, self.mean_force,
                                     accel_sign=c.accel_sign, gravity_window_s=c.gravity_window_s)
            if inertial is not None:
                T_pred[:3, 3] = T_base[:3, 3] + inertial.displacement_m
        return T_pred, gyro, inertial

    def _update_inertial(self, step: InertialStep, T: NDArray[np.float64], T_pred: NDArray[np.float64],
                         dt: float) -> None:
        """The velocity after a tracked frame: the dead-reckoned one, corrected by a share ``velocity_gain`` of
        the position innovation per second (an alpha-beta filter on the registration's answer)."""
        innovation = T[:3, 3] - T_pred[:3, 3]
        self.v_world = step.velocity_m_s + self.config.motion.velocity_gain * innovation / max(dt, 1e-6)
        self.mean_force = step.mean_force_world

    def _fuse_prior(self, result: RegistrationResult, T_pred: NDArray[np.float64], stamp: float, *,
                    gyro: bool, accel: bool) -> NDArray[np.float64]:
        """The registration and the prediction combined by their information (:mod:`lidarslam.depth3d.motion`):
        the rotation part with a gyro rotation, the translation part with an inertial one (a constant-velocity
        guess is no measurement: without an IMU it cost 7-Scenes 0.2 cm and broke fast synthetic sweeps);
        the registration alone for a back end without a Hessian or after a coast longer than max_coast_s."""
        c = self.config.motion
        dt = stamp - self.stamps[self._last_tracked()]
        if result.hessian is None or dt > c.max_coast_s:
            return result.T_target_source
        P = prior_information(dt, gyro=gyro, gyro_sigma_deg_per_s=c.gyro_sigma_deg_per_s,
                              translation_sigma_m_per_s2=c.accel_sigma_m_per_s2 if accel else 0.0)
        return orthonormalized(fuse_with_prior(result.T_target_source, result.hessian, T_pred, P))

    def _update_velocity(self, T_prev: NDArray[np.float64], T: NDArray[np.float64], dt: float, *, lost: bool) -> None:
        """Exponential average of the body velocity (6,) per second with time constant velocity_window_s;
        held while lost (the prediction coasts from the last tracked frame, at most max_coast_s)."""
        if lost or dt <= 0:
            return
        alpha = dt / (self.config.motion.velocity_window_s + dt)
        self.velocity = (1 - alpha) * self.velocity + alpha * se3_log(se3_inverse(T_prev) @ T) / dt

    def _registration(self) -> Registration:
        if self._native.registration is None:
            self._native.registration = make_registration(self.config.registration)
        return self._native.registration

    def _target(self, keyframe_ids: list[int]) -> Prepared:
        """The keyframes' points in the world, merged per voxel, with covariances and a KD-tree.
        Rebuilt only when the window of keyframes changes (a new keyframe, an optimised graph)."""
        pts = np.vstack([transform_points_3d(self.keyframes[i].T_world_camera, self.keyframes[i].points)
                         for i in keyframe_ids])
        scale = min(self.keyframes[i].scale for i in keyframe_ids)
        return self._registration().preprocess(pts, self.config.keyframes.target_voxel_m * scale, as_target=True)

    def _register_local(self, source: Prepared, T_pred: NDArray[np.float64]) -> RegistrationResult:
        ids = list(range(max(0, len(self.keyframes) - self.config.keyframes.local_map_size), len(self.keyframes)))
        key = tuple(ids)
        if self._native.local_map is None or self._native.local_map_key != key:
            self._native.local_map = self._target(ids)
            self._native.local_map_key = key
        res = self._registration().align(self._native.local_map, source, T_pred)
        self._native.extra["last"] = res
        return res

    def _trusted(self, result: RegistrationResult, T_pred: NDArray[np.float64], *, relaxed: bool = False) -> bool:
        c = self.config.tracking
        delta = se3_inverse(T_pred) @ result.T_target_source
        scale = 2.0 if relaxed else 1.0
        return bool(
            is_rigid(result.T_target_source)
            and result.fitness >= c.min_fitness
            and np.linalg.norm(delta[:3, 3]) <= c.max_correction_m * scale
            and np.degrees(rotation_angle(delta[:3, :3])) <= c.max_correction_deg * scale
        )

    def _relocalize(self, source: Prepared, T_pred: NDArray[np.float64]) -> RegistrationResult | None:
        """Register against the keyframes nearest the prediction, with a wider correspondence radius."""
        c = self.config.tracking
        positions = np.array([kf.T_world_camera[:3, 3] for kf in self.keyframes])
        order = np.argsort(np.linalg.norm(positions - T_pred[:3, 3], axis=1), kind="stable")
        ids = sorted(int(i) for i in order[: c.relocalize_keyframes])
        target = self._target(ids)
        reg = self._registration()
        wide = make_registration(replace(self.config.registration,
                                         max_correspondence_m=c.relocalize_correspondence_m))
        coarse = wide.align(wide.prepare(target.points, as_target=True), wide.prepare(source.points, as_target=False),
                            T_pred)
        return reg.align(target, source, coarse.T_target_source)

    def _record(self, frame: DepthFrame, T: NDArray[np.float64], *, lost: bool) -> None:
        anchor = len(self.keyframes) - 1 if self.keyframes else 0
        T_anchor = self.keyframes[anchor].T_world_camera if self.keyframes else np.eye(4)
        self.stamps.append(frame.stamp)
        self.frame_indices.append(frame.index)
        self.anchors.append(anchor)
        self.T_anchor_frame.append(orthonormalized(se3_inverse(T_anchor) @ T))
        self.lost.append(lost)

    def _skip(self, frame: DepthFrame, reason: str) -> NDArray[np.float64]:
        self.skipped.append(reason)
        if not self.keyframes:
            return np.eye(4)
        T, _, _ = self._predict(frame.stamp)
        self._update_velocity(T, T, 0.0, lost=True)
        self._record(frame, T, lost=True)
        return T

    def _is_keyframe(self, T: NDArray[np.float64]) -> bool:
        c = self.config.keyframes
        delta = se3_inverse(self.keyframes[-1].T_world_camera) @ T
        return bool(np.linalg.norm(delta[:3, 3]) >= c.translation_m
                    or np.degrees(rotation_angle(delta[:3, :3])) >= c.rotation_deg)

    def _add_keyframe(self, frame: DepthFrame, T: NDArray[np.float64]) -> None:
        c = self.config.preprocess
        stride = self._stride(frame)
        dense = self._points(frame, stride)
        mask = frame.valid_mask(min_confidence=c.min_confidence, min_depth_m=c.min_depth_m,
                                max_depth_m=c.max_depth_m, stride=stride)
        depth = np.where(mask, frame.depth[::stride, ::stride], 0.0).astype(np.float32)
        K = frame.K.copy()
        K[:2, :] /= stride
        if self.keyframes:
            prev = len(self.keyframes) - 1
            self.edges.append(self._odometry_edge(prev, len(self.keyframes), self.keyframes[prev].T_world_camera, T))
        scale = self._scale(dense)
        self.keyframes.append(Keyframe(frame.index, frame.stamp, orthonormalized(T),
                                       cloud.voxel_downsample(dense, self.config.keyframes.target_voxel_m * scale),
                                       cloud.voxel_downsample(dense, self.config.map.voxel_m * scale), depth, K,
                                       scale))
        # this frame is the new keyframe's origin
        if self.anchors and self.frame_indices[-1] == frame.index:
            self.anchors[-1] = len(self.keyframes) - 1
            self.T_anchor_frame[-1] = np.eye(4)

    def _odometry_edge(self, i: int, j: int, T_i: NDArray[np.float64], T_j: NDArray[np.float64]) -> Edge:
        c = self.config.loop
        sig = np.array([c.odometry_sigma_rad] * 3 + [c.odometry_sigma_m] * 3)
        return Edge(i, j, se3_inverse(T_i) @ T_j, sig)

    def _loop_target(self, j: int, k: int) -> Prepared:
        """Keyframes j-2..j+2 (none newer than the loop gap allows) in the world, prepared once and reused
        by the next keyframes that see the same place (cleared when the graph moves the poses)."""
        target = self._native.keyframe_clouds.get(j)
        if target is None:
            ids = [i for i in range(j - 2, j + 3) if 0 <= i <= k - self.config.loop.min_keyframe_gap]
            target = self._native.keyframe_clouds[j] = self._target(ids)
        return target

    def _close_loop(self) -> None:
        """Try the new keyframe (its points, camera frame) against old keyframes near it; on a verified loop
        (enough of it matched, a small correction), add the edge and optimise the graph."""
        c = self.config.loop
        k = len(self.keyframes) - 1
        if not c.enabled or k < c.min_keyframe_gap:
            return
        cur = self.keyframes[k]
        candidates = []
        for j in range(k - c.min_keyframe_gap + 1):
            old = self.keyframes[j]
            dist = float(np.linalg.norm(old.T_world_camera[:3, 3] - cur.T_world_camera[:3, 3]))
            view = np.degrees(np.arccos(np.clip(old.T_world_camera[:3, 2] @ cur.T_world_camera[:3, 2], -1, 1)))
            if dist <= c.radius_m and view <= c.max_angle_deg:
                candidates.append((dist, j))
        reg = self._registration()
        source = reg.prepare(cur.points, as_target=False) if candidates else None
        for _, j in sorted(candidates)[:2]:
            assert source is not None
            res = reg.align(self._loop_target(j, k), source, cur.T_world_camera)
            correction = se3_inverse(cur.T_world_camera) @ res.T_target_source
            if res.fitness < c.min_fitness or np.linalg.norm(correction[:3, 3]) > c.max_correction_m:
                continue
            T_j_k = se3_inverse(self.keyframes[j].T_world_camera) @ res.T_target_source
            sig = np.array([c.loop_sigma_rad] * 3 + [c.loop_sigma_m] * 3)
            self.edges.append(Edge(j, k, T_j_k, sig, loop=True))
            self.loops += 1
            self._optimize()
            return

    def _optimize(self) -> None:
        poses = np.stack([kf.T_world_camera for kf in self.keyframes])
        optimised = optimize_pose_graph(poses, self.edges)
        for kf, T in zip(self.keyframes, optimised, strict=True):
            kf.T_world_camera = orthonormalized(T)
        self._native.local_map = None  # the local map is rebuilt from the optimised poses
        self._native.keyframe_clouds.clear()

    # -- the seed replica -------------------------------------------------------------------------
    def _add_frame_seed(self, frame: DepthFrame) -> NDArray[np.float64]:
        import open3d as o3d

        c, p = self.config.seed, self.config.preprocess
        pts = frame.points(min_confidence=p.min_confidence, min_depth_m=p.min_depth_m, max_depth_m=p.max_depth_m,
                           stride=self._stride(frame))
        pts = cloud.voxel_downsample(pts, c.map_voxel_m)
        if len(pts) < p.min_points:
            self.skipped.append(f"frame {frame.index}: {len(pts)} valid points")
            T = self.seed_poses[-1] if self.seed_poses else np.eye(4)
            self._record_seed(frame, T, lost=bool(self.seed_poses))
            return T
        if not self.seed_poses:
            T = np.eye(4)
        else:
            reg = o3d.pipelines.registration
            target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.seed_map))
            source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            res = reg.registration_icp(source, target, c.max_correspondence_m, self.seed_poses[-1],
                                       reg.TransformationEstimationPointToPoint(),
                                       reg.ICPConvergenceCriteria(max_iteration=self.config.registration.max_iterations))
            T = np.array(res.transformation)
        self.seed_map = np.vstack([self.seed_map, transform_points_3d(T, pts)])
        if len(self.seed_poses) % c.filter_every == 0:
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.seed_map))
            pcd, _ = pcd.remove_statistical_outlier(c.sor_neighbors, c.sor_std_ratio)
            pcd = pcd.voxel_down_sample(c.map_voxel_m)
            self.seed_map = np.asarray(pcd.points).copy()
        self._record_seed(frame, T, lost=False)
        return T

    def _record_seed(self, frame: DepthFrame, T: NDArray[np.float64], *, lost: bool) -> None:
        self.seed_poses.append(T.copy())
        self.stamps.append(frame.stamp)
        self.frame_indices.append(frame.index)
        self.lost.append(lost)

    # -- results ----------------------------------------------------------------------------------
    def trajectory(self) -> Trajectory:
        """T_world_camera of every tracked frame, at the frames' own stamps (optimised keyframes applied)."""
        if self.config.mode == "seed":
            poses = np.stack(self.seed_poses) if self.seed_poses else np.zeros((0, 4, 4))
        else:
            poses = np.stack([self._pose(k) for k in range(len(self.stamps))]) if self.stamps else np.zeros((0, 4, 4))
        return Trajectory(np.array(self.stamps, dtype=np.float64), poses)

    def stats(self) -> MapperStats:
        return MapperStats(len(self.stamps), len(self.keyframes), int(sum(self.lost)), len(self.skipped),
                           self.relocalized, self.loops, tuple(self.skipped))

    def map_points(self, *, filtered: bool = True) -> NDArray[np.float64]:
        """The global map (M, 3) metres: keyframe points at their optimised poses, averaged per voxel,
        then statistical and radius outlier removal (``filtered``)."""
        c = self.config.map
        if self.config.mode == "seed":
            return self.seed_map.copy()
        if not self.keyframes:
            return np.zeros((0, 3))
        pts = np.vstack([transform_points_3d(kf.T_world_camera, kf.map_points) for kf in self.keyframes])
        pts = cloud.voxel_downsample(pts, c.voxel_m)
        if filtered:
            pts = pts[cloud.statistical_outlier_mask(pts, neighbors=c.sor_neighbors, std_ratio=c.sor_std_ratio)]
            pts = pts[cloud.radius_outlier_mask(pts, radius_m=c.radius_m, min_neighbors=c.radius_min_neighbors)]
        return pts

    def mesh(self) -> Any:
        """A TSDF mesh (open3d TriangleMesh) fused from the keyframes' depth at their optimised poses."""
        import open3d as o3d

        if self.config.mode == "seed" or not self.keyframes:
            raise DepthError("a TSDF mesh needs keyframes: run the default mode on at least one frame")
        c = self.config.map
        # A uniform volume over the map's bounds (Open3D 0.20's ScalableTSDFVolume extracts nothing here);
        # at most 256 voxels an edge, so a large map gets coarser voxels rather than gigabytes.
        pts = np.vstack([transform_points_3d(kf.T_world_camera, kf.points) for kf in self.keyframes])
        lo, hi = pts.min(axis=0) - 2 * c.tsdf_truncation_m, pts.max(axis=0) + 2 * c.tsdf_truncation_m
        length = float((hi - lo).max())
        resolution = int(min(256, max(16, np.ceil(length / c.tsdf_voxel_m))))
        volume = o3d.pipelines.integration.UniformTSDFVolume(
            length=length, resolution=resolution, sdf_trunc=max(c.tsdf_truncation_m, 3 * length / resolution),
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor, origin=lo.reshape(3, 1))
        for kf in self.keyframes:
            h, w = kf.depth.shape
            intr = o3d.camera.PinholeCameraIntrinsic(w, h, kf.K[0, 0], kf.K[1, 1], kf.K[0, 2], kf.K[1, 2])
            depth = o3d.geometry.Image(np.ascontiguousarray(kf.depth))  # type: ignore[call-overload]
            color = o3d.geometry.Image(np.zeros((h, w, 3), dtype=np.uint8))  # type: ignore[call-overload]
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                color, depth, depth_scale=1.0, depth_trunc=self.config.preprocess.max_depth_m,
                convert_rgb_to_intensity=False)
            volume.integrate(rgbd, intr, se3_inverse(kf.T_world_camera))
        mesh = volume.extract_triangle_mesh()
        mesh.compute_vertex_normals()
        return mesh
