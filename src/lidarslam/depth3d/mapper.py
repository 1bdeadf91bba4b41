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

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d import cloud
from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.frame import DepthFrame, ImuSamples, ray_directions
from lidarslam.depth3d.keyframe import Keyframe, MapperStats, is_rigid
from lidarslam.depth3d.loop_closure import LoopVerifier, keyframe_target, loop_candidates
from lidarslam.depth3d.mesh import tsdf_mesh
from lidarslam.depth3d.motion import (
    InertialStep,
    constant_velocity_information,
    fuse_with_prior,
    inertial_step,
    prior_information,
    se3_exp,
    se3_log,
    weakly_constrained,
)
from lidarslam.depth3d.pose_graph import Edge, optimize_pose_graph
from lidarslam.depth3d.prior_gicp import gaussian_source, inlier_fraction, refine_with_prior, target_points
from lidarslam.depth3d.registration import (
    Prepared,
    Registration,
    RegistrationResult,
    make_registration,
    orthonormalized,
)
from lidarslam.depth3d.seed import seed_extend_map, seed_frame_points, seed_register
from lidarslam.errors import DepthError
from lidarslam.geometry.se3 import rotation_angle, se3_inverse, transform_points_3d
from lidarslam.geometry.trajectory import Trajectory


@dataclass(eq=False)
class _Native:
    """Handles rebuilt on demand, never pickled."""

    registration: Registration | None = None
    local_map: Prepared | None = None
    local_map_key: tuple[int, ...] = ()
    rays: dict[tuple[bytes, tuple[int, int], int], NDArray[np.float64]] = field(default_factory=dict)
    loops: LoopVerifier | None = None
    extra: dict[str, Any] = field(default_factory=dict)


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
        self.restarts = 0  # frames taken at their prediction after restart_after_lost lost ones
        self.prior_rescued = 0  # of the relocalized: by GICP with the prior inside, from the prediction
        self.skipped: list[str] = []
        self.keyframes: list[Keyframe] = []
        self.edges: list[Edge] = []
        self.loops = 0
        self.local_map_end = 0  # the local map holds keyframes up to (excluding) this one
        self.loop_queue: list[tuple[int, int]] = []  # (new keyframe k, old keyframe j) to verify, oldest first
        self.velocity = np.zeros(6)
        self.velocity_age_s = 0.0  # seconds of tracked motion averaged into velocity (the CV prior's warm-up)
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
        # a checkpoint from before these fields: loops were verified at once, the map held every keyframe
        state.setdefault("loop_queue", [])
        state.setdefault("local_map_end", len(state["keyframes"]))
        state.setdefault("restarts", 0)
        state.setdefault("prior_rescued", 0)
        state.setdefault("velocity_age_s", 0.0)
        self.__dict__.update(state)
        self._native = _Native()

    # -- streaming inertial data -----------------------------------------------------------------
    def add_imu(self, samples: ImuSamples) -> None:
        """Append inertial samples that arrived with a frame (feed them before that frame).

        The mapper reads the gyro and accelerometer from the last tracked frame to the new frame's stamp, so a
        frame's prior needs the samples up to the first one after its stamp; with those present the streamed
        run equals the run given all samples up front (``imu=``) to the bit. Samples older than the last one at or
        before the last tracked frame are dropped (no later frame reads them), so a checkpoint stays small.
        Samples at or before the newest one held are ignored (a re-sent overlap).
        """
        held = self.imu
        if held is None:
            held = ImuSamples(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), samples.R_camera_imu,
                              samples.accel_sign)
        elif self.stamps:
            held = held.since(self.stamps[self._last_tracked()])
        self.imu = held.appended(samples)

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
        lost = relocalizing = rescued = False
        if not self._trusted(result, T_pred) and self.local_map_end < len(self.keyframes):
            self.local_map_end = len(self.keyframes)  # the local map lagged: refresh it, try again
            result = self._register_local(source, T_pred)
        if not self._trusted(result, T_pred):  # GICP alone ran off: GICP with the prior inside, from the prediction
            rescue = self._rescue_with_prior(source, T_pred, frame.stamp, gyro=gyro, accel=inertial is not None)
            if rescue is not None and self._trusted(rescue, T_pred):
                result, rescued = rescue, True
                self.relocalized += 1
                self.prior_rescued += 1
        if not self._trusted(result, T_pred):  # lost: re-localise against more of the map
            relocalizing = True
            retry = self._relocalize(source, T_pred)
            if self._trusted(retry, T_pred, relaxed=True):
                result = retry
                self.relocalized += 1
            else:
                lost = True
        restart = lost and self._lost_run() >= self.config.tracking.restart_after_lost
        if restart:  # the view has left the map (a fast turn): go on from the prediction as a new keyframe
            lost = False
            self.restarts += 1
        # the registration weighed against the motion prior (gyro rotation, inertial translation)
        accel = inertial is not None
        if lost or restart:
            T = T_pred
        elif rescued:  # the prior is inside already
            T = result.T_target_source
        else:
            T = self._fuse_prior(result, T_pred, frame.stamp, gyro=gyro, accel=accel)
        if not lost and not relocalizing and not rescued:  # the prior inside GICP, correspondences at the fused pose
            T = self._refine_with_prior(source, T, T_pred, frame.stamp, gyro=gyro, accel=accel,
                                        free=result)
        if inertial is not None and not lost:
            self._update_inertial(inertial, T, T_pred, frame.stamp - self.stamps[self._last_tracked()])
        base = self._last_tracked()
        self._update_velocity(self._pose(base), T, frame.stamp - self.stamps[base], lost=lost)
        self._record(frame, T, lost=lost)
        if not lost and (restart or self._is_keyframe(T)):
            self._add_keyframe(frame, T)
            self._queue_loop_candidates()  # old keyframes near the new one, verified later, one a frame
        if not lost and not relocalizing:  # a frame's budget: tracking, then at most one loop candidate
            self._verify_next_loop()  # coarse check, fine ICP; an accepted loop optimises the pose graph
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

    def _lost_run(self) -> int:
        """How many of the latest frames were lost in a row."""
        run = 0
        while run < len(self.lost) and self.lost[-1 - run]:
            run += 1
        return run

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
                                     accel_sign=self._accel_sign(), gravity_window_s=c.gravity_window_s)
            if inertial is not None:
                T_pred[:3, 3] = T_base[:3, 3] + inertial.displacement_m
        return T_pred, gyro, inertial

    def _accel_sign(self) -> float:
        """The samples' own accelerometer convention (a reader declares its device's), else motion.accel_sign."""
        declared = getattr(self.imu, "accel_sign", None)  # samples pickled before the field have none
        return float(declared) if declared is not None else self.config.motion.accel_sign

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
        the rotation part with a gyro rotation, the translation part with an inertial one, a part without an IMU
        with the constant velocity (:meth:`_prior_info`; with a fixed sigma it held the synthetic sweeps' near-exact
        registrations to a lagging prediction, 0.06 -> 3.6 cm at 1 m/s²: scaled by each registration's residual
        0.6 cm, the warm-up 0.63 -> 0.56); the registration alone for a back end without a Hessian or after a coast
        longer than max_coast_s."""
        c = self.config.motion
        dt = stamp - self.stamps[self._last_tracked()]
        if result.hessian is None or dt > c.max_coast_s:
            return result.T_target_source
        P = self._prior_info(dt, gyro=gyro, accel=accel, free=result)
        return orthonormalized(fuse_with_prior(result.T_target_source, result.hessian, T_pred, P))

    def _prior_info(self, dt: float, *, gyro: bool, accel: bool,
                    free: RegistrationResult | None = None) -> NDArray[np.float64]:
        """(6, 6) information of the prediction: the gyro's rotation and the inertial translation
        (:func:`prior_information`); a part the IMU does not give comes from the constant velocity
        (:func:`constant_velocity_information`, once ``cv_warmup_s`` of motion is averaged into it); against the
        free registration ``free`` it is scaled by that registration's mean cost per inlier over
        ``cv_reference_cost`` and kept only along the directions its Hessian leaves weak
        (:func:`weakly_constrained`, ``cv_max_info_ratio``)."""
        c = self.config.motion
        P = prior_information(dt, gyro=gyro, gyro_sigma_deg_per_s=c.gyro_sigma_deg_per_s,
                              translation_sigma_m_per_s2=c.accel_sigma_m_per_s2 if accel else 0.0)
        if self.velocity_age_s < c.cv_warmup_s or dt > c.max_coast_s:
            return P
        cv = constant_velocity_information(dt, c.velocity_window_s, accel_sigma_m_per_s2=0.0 if accel else
                                           c.cv_accel_sigma_m_per_s2, angular_accel_sigma_rad_per_s2=0.0 if gyro
                                           else c.cv_angular_accel_sigma_rad_per_s2)
        if free is not None and free.hessian is not None:
            if c.cv_reference_cost > 0 and free.cost is not None and free.inliers > 0:
                cv = cv * (free.cost / free.inliers / c.cv_reference_cost)
            cv = weakly_constrained(cv, free.hessian, c.cv_max_info_ratio)
        return P + cv

    def _refine_with_prior(self, source: Prepared, T: NDArray[np.float64], T_pred: NDArray[np.float64],
                           stamp: float, *, gyro: bool, accel: bool,
                           free: RegistrationResult | None = None) -> NDArray[np.float64]:
        """``motion.prior_iterations`` Gauss-Newton steps of GICP against the local map with the motion prior
        inside (:mod:`lidarslam.depth3d.prior_gicp`), from the fused pose; small_gicp GICP only (the other back
        ends keep no covariances or give no Hessian)."""
        out = self._prior_gicp(source, T, T_pred, stamp, gyro=gyro, accel=accel,
                               iterations=self.config.motion.prior_iterations, free=free)
        return T if out is None else out[0]

    def _rescue_with_prior(self, source: Prepared, T_pred: NDArray[np.float64], stamp: float, *, gyro: bool,
                           accel: bool) -> RegistrationResult | None:
        """GICP with the prior inside from the prediction, ``tracking.prior_rescue_iterations`` steps, for a frame
        whose free GICP was not trusted; judged like any registration by the caller (fitness at the refined pose,
        the correction from the prediction). In a fast turn at 10 Hz the free optimum slid 0.5-0.9 m and 15-21
        degrees along weakly constrained directions while the refinement kept 43-65 % of the points matched
        within centimetres of the prediction. None where the refinement does not apply (see
        :meth:`_prior_gicp`)."""
        n = self.config.tracking.prior_rescue_iterations
        out = self._prior_gicp(source, T_pred, T_pred, stamp, gyro=gyro, accel=accel, iterations=n) if n > 0 else None
        if out is None:
            return None
        T, fitness = out
        return RegistrationResult(T, fitness, n, True, "prior-gicp", None)

    def _prior_gicp(self, source: Prepared, T: NDArray[np.float64], T_pred: NDArray[np.float64], stamp: float, *,
                    gyro: bool, accel: bool, iterations: int,
                    free: RegistrationResult | None = None) -> tuple[NDArray[np.float64], float] | None:
        """(T_world_camera (4, 4), fitness in [0, 1] at it) after GICP with the prior inside from ``T``; None
        without a prior (no IMU, a coast past max_coast_s, frames at most ``prior_after_s`` apart), for back ends
        other than small_gicp GICP, without iterations. A non-rigid answer returns ``T``."""
        c = self.config.motion
        dt = stamp - self.stamps[self._last_tracked()]
        reg = self._registration()
        target = self._native.local_map
        if (iterations <= 0 or reg.name != "small-gicp" or target is None or dt > c.max_coast_s
                or dt <= c.prior_after_s):
            return None
        P = self._prior_info(dt, gyro=gyro, accel=accel, free=free)
        if not np.any(P):
            return None
        cached = self._native.extra.get("target_points")
        if cached is None or cached[0] is not target:  # a numpy copy of the map's points, once per map
            cached = (target, target_points(target.native[0]))
            self._native.extra["target_points"] = cached
        radius = self.config.registration.max_correspondence_m
        gauss = gaussian_source(source.native[0])
        refined = orthonormalized(refine_with_prior(cached[1], target.native[1], gauss, T, T_pred, P,
                                                    max_correspondence_m=radius, iterations=iterations))
        T_out = refined if is_rigid(refined) else T
        return T_out, inlier_fraction(target.native[1], gauss, T_out, max_correspondence_m=radius)

    def _update_velocity(self, T_prev: NDArray[np.float64], T: NDArray[np.float64], dt: float, *, lost: bool) -> None:
        """Exponential average of the body velocity (6,) per second with time constant velocity_window_s;
        held while lost (the prediction coasts from the last tracked frame, at most max_coast_s)."""
        if lost or dt <= 0:
            return
        alpha = dt / (self.config.motion.velocity_window_s + dt)
        self.velocity = (1 - alpha) * self.velocity + alpha * se3_log(se3_inverse(T_prev) @ T) / dt
        self.velocity_age_s = self.velocity_age_s + dt if dt <= self.config.motion.max_coast_s else 0.0

    def _registration(self) -> Registration:
        if self._native.registration is None:
            self._native.registration = make_registration(self.config.registration)
        return self._native.registration

    def _target(self, keyframe_ids: list[int]) -> Prepared:
        """The keyframes merged in the world (:func:`keyframe_target`). Rebuilt only when the window of keyframes
        changes (a new keyframe, an optimised graph)."""
        return keyframe_target(self._registration(), self.keyframes, keyframe_ids,
                               self.config.keyframes.target_voxel_m)

    def _register_local(self, source: Prepared, T_pred: NDArray[np.float64]) -> RegistrationResult:
        """Against the last ``local_map_size`` keyframes before ``local_map_end``, which moves to the newest keyframe
        once ``local_map_every`` have been added (or when a frame does not fit: see add_frame); it is state, so a
        resumed mapper rebuilds the same map."""
        c = self.config.keyframes
        n = len(self.keyframes)
        if self.local_map_end == 0 or n - self.local_map_end >= max(1, c.local_map_every):
            self.local_map_end = n
        end = self.local_map_end
        ids = list(range(max(0, end - c.local_map_size), end))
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

    def _relocalize(self, source: Prepared, T_pred: NDArray[np.float64]) -> RegistrationResult:
        """Against the ``relocalize_keyframes`` keyframes nearest the prediction: a pass with a wide correspondence
        radius, then a normal one, both on the one prepared target. (A wide pass on the cached local map was measured as
        a first attempt: trusted as loosely it cost stray-office-a @10 Hz 4 cm of ATE, trusted as tracking is it
        never passed and only added 90 ms.)"""
        c = self.config.tracking
        reg = self._registration()
        positions = np.array([kf.T_world_camera[:3, 3] for kf in self.keyframes])
        order = np.argsort(np.linalg.norm(positions - T_pred[:3, 3], axis=1), kind="stable")
        target = self._target(sorted(int(i) for i in order[: c.relocalize_keyframes]))
        wide = reg.align(target, source, T_pred, max_correspondence_m=c.relocalize_correspondence_m)
        return reg.align(target, source, wide.T_target_source)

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

    def _queue_loop_candidates(self) -> None:
        """Queue the new keyframe's candidates; the newest ``loop.max_queued`` are kept, so a burst of
        keyframes cannot pile up work."""
        self.loop_queue.extend(loop_candidates(self.keyframes, self.config.loop))
        del self.loop_queue[: max(0, len(self.loop_queue) - self.config.loop.max_queued)]

    def _verify_next_loop(self) -> None:
        """Verify the oldest queued candidate; an accepted loop adds its edge and optimises the graph."""
        if not self.loop_queue:
            return
        k, j = self.loop_queue.pop(0)
        if self._native.loops is None:
            self._native.loops = LoopVerifier(self._registration(), self.config.loop,
                                              self.config.keyframes.target_voxel_m)
        edge = self._native.loops.verify(self.keyframes, k, j)
        if edge is None:
            return
        self.edges.append(edge)
        self.loops += 1
        self.loop_queue = [(kk, jj) for kk, jj in self.loop_queue if kk != k]  # one loop edge per keyframe
        self._optimize()

    def _optimize(self) -> None:
        poses = np.stack([kf.T_world_camera for kf in self.keyframes])
        optimised = optimize_pose_graph(poses, self.edges)
        for kf, T in zip(self.keyframes, optimised, strict=True):
            kf.T_world_camera = orthonormalized(T)
        self._native.local_map = None  # the local map is rebuilt from the optimised poses
        if self._native.loops is not None:
            self._native.loops.poses_moved()

    # -- the seed replica (lidarslam.depth3d.seed) ------------------------------------------------
    def _add_frame_seed(self, frame: DepthFrame) -> NDArray[np.float64]:
        c = self.config
        pts = seed_frame_points(frame, c.preprocess, c.seed, self._stride(frame))
        if len(pts) < c.preprocess.min_points:
            self.skipped.append(f"frame {frame.index}: {len(pts)} valid points")
            T = self.seed_poses[-1] if self.seed_poses else np.eye(4)
            self._record_seed(frame, T, lost=bool(self.seed_poses))
            return T
        T = seed_register(self.seed_map, pts, self.seed_poses[-1], c.seed, c.registration.max_iterations) \
            if self.seed_poses else np.eye(4)
        self.seed_map = seed_extend_map(self.seed_map, pts, T, c.seed,
                                        filter_now=len(self.seed_poses) % c.seed.filter_every == 0)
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
                           self.relocalized, self.loops, tuple(self.skipped), self.restarts)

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
        if self.config.mode == "seed" or not self.keyframes:
            raise DepthError("a TSDF mesh needs keyframes: run the default mode on at least one frame")
        return tsdf_mesh(self.keyframes, self.config.map, self.config.preprocess.max_depth_m)
