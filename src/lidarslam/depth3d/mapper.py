"""The 3D depth mapper: depth frames in, camera poses, a global map and a mesh out.

``Mapper3D.add_frame`` reads like KISS-ICP's loop (Vizzo et al. 2023): preprocess the frame, predict its
pose (gyro rotation, accelerometer or constant-velocity translation), register it against the local map of
recent keyframes, check the result, weigh it against the prediction by their information
(:mod:`lidarslam.depth3d.motion`), keep a keyframe now and then and close loops on it in a GTSAM pose graph.
``mode="seed"`` is another mapper, :class:`lidarslam.depth3d.seed.SeedMapper3D`, which replays the seed pipeline
(Kazan, "Indoor SLAM using ICP and an iPhone": point-to-point ICP of every frame against the global map,
statistical outlier removal and downsampling of the map); :func:`make_mapper` picks the mapper of a config.

The class holds the state and the loop; the steps are plain functions in their own modules:
:mod:`~lidarslam.depth3d.preprocess` (the tracking source), :mod:`~lidarslam.depth3d.tracking` (prediction, the
prior's information, fusion, GICP with the prior inside, the trust check, re-localisation) and
:mod:`~lidarslam.depth3d.keyframes` (keyframes, odometry edges, the loop queue, the pose graph).

State is numpy and plain python only, so a mapper pickles and the copy continues to the identical result;
small_gicp/Open3D handles are rebuilt lazily. The device poses of the frames are never read.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d import keyframes, preprocess, tracking
from lidarslam.depth3d.config import GyroCalibrationConfig, MapperConfig, MotionConfig, config_to_dict
from lidarslam.depth3d.gyro_calibration import GyroCalibrator
from lidarslam.depth3d.keyframe import Keyframe, MapperStats
from lidarslam.depth3d.loop_closure import LoopVerifier, keyframe_target
from lidarslam.depth3d.mapfile import SavedMap3D
from lidarslam.depth3d.mapper_base import DepthMapper
from lidarslam.depth3d.mesh import tsdf_mesh
from lidarslam.depth3d.motion import InertialStep
from lidarslam.depth3d.pose_graph import Edge
from lidarslam.depth3d.refine import refine_keyframes, should_refine
from lidarslam.depth3d.registration import (
    Prepared,
    Registration,
    RegistrationResult,
    make_registration,
    orthonormalized,
)
from lidarslam.depth3d.seed import SeedMapper3D
from lidarslam.errors import ConfigError, DepthError
from lidarslam.geometry.se3 import rotation_angle, se3_inverse
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.types.depth import DepthFrame, ImuSamples

#: A change of the camera-IMU rotation in use beyond this (an axis mix-up found) restarts the accelerometer's running
#: gravity and velocity; the fine fit's changes of a few degrees the running mean absorbs.
AXES_RESET_DEG = 10.0


@dataclass(eq=False)
class _Native:
    """Handles rebuilt on demand, never pickled."""

    registration: Registration | None = None
    local_map: Prepared | None = None
    local_map_key: tuple[int, ...] = ()
    rays: preprocess.RayCache = field(default_factory=dict)
    loops: LoopVerifier | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    calibrated: tuple[Any, Any, ImuSamples | None] = (None, None, None)  # (imu, fit, the imu with the fit applied)


def make_mapper(config: MapperConfig | None = None, *, imu: ImuSamples | None = None) -> DepthMapper:
    """The mapper of ``config`` (default ``MapperConfig()``): :class:`Mapper3D`, or for mode "seed"
    :class:`lidarslam.depth3d.seed.SeedMapper3D`."""
    config = config or MapperConfig()
    if config.mode == "seed":
        return SeedMapper3D(config, imu=imu)
    return Mapper3D(config, imu=imu)


def continue_mapper(saved: SavedMap3D, T_world_camera: NDArray[np.float64], config: MapperConfig | None = None,
                    *, imu: ImuSamples | None = None) -> DepthMapper:
    """The mapper of ``config`` (the saved map's own by default) going on with ``saved`` from ``T_world_camera``:
    :meth:`Mapper3D.continuing`, or for mode "seed" :meth:`lidarslam.depth3d.seed.SeedMapper3D.continuing`."""
    config = config or saved.mapper_config()
    if config.mode == "seed":
        return SeedMapper3D.continuing(saved, T_world_camera, config, imu=imu)
    return Mapper3D.continuing(saved, T_world_camera, config, imu=imu)


@dataclass(frozen=True)
class _Tracking:
    """How a frame was registered: the result taken, GICP's own (before any rescue), and the outcome."""

    result: RegistrationResult
    free: RegistrationResult
    lost: bool  # nothing trusted: the frame keeps its prediction
    relocalizing: bool  # the local map failed: registered against the keyframes near the prediction
    rescued: bool  # taken from GICP with the prior inside
    restart: bool  # lost once too often in a row: tracking goes on from the prediction as a new keyframe


class Mapper3D(DepthMapper):
    """Incremental 3D mapping of depth frames. ``add_frame(frame) -> T_world_camera (4, 4)``.

    imu: optional gyro samples for the rotation prior (the frames' device poses are never used).
    """

    def __init__(self, config: MapperConfig | None = None, *, imu: ImuSamples | None = None) -> None:
        config = config or MapperConfig()
        if config.mode == "seed":
            raise ConfigError("mapper mode 'seed' is SeedMapper3D's (lidarslam.depth3d.seed; make_mapper picks the "
                              "mapper of a config)")
        super().__init__(config, imu)
        self.anchors: list[int] = []  # keyframe each frame is expressed in
        self.T_anchor_frame: list[NDArray[np.float64]] = []
        self.relocalized = 0
        self.restarts = 0  # frames taken at their prediction after restart_after_lost lost ones
        self.prior_rescued = 0  # of the relocalized: by GICP with the prior inside, from the prediction
        self.keyframes: list[Keyframe] = []
        self.edges: list[Edge] = []
        self.loops = 0
        self.local_map_end = 0  # the local map holds keyframes up to (excluding) this one
        self.loop_queue: list[tuple[int, int]] = []  # (new keyframe k, old keyframe j) to verify, oldest first
        self.velocity = np.zeros(6)
        self.velocity_age_s = 0.0  # seconds of tracked motion averaged into velocity (the CV prior's warm-up)
        self.v_world: NDArray[np.float64] | None = None  # inertial velocity (3,) m/s, world frame
        self.mean_force: NDArray[np.float64] | None = None  # running mean of the world-frame specific force
        self.refined_edges = 0  # pair edges of the final refinement (finish()), 0 before it
        self.session = 0  # this capture's number in the map (continuing(): one more than the saved map's)
        self.session_start = 0  # its first keyframe: the local map holds none older
        self.start_pose: NDArray[np.float64] | None = None  # continuing(): T_world_camera of the first frame
        self.gyro_calibrator = GyroCalibrator(config.motion.gyro_calibration)  # the gyro checked against the depth
        self.imu_axes: NDArray[np.float64] | None = None  # R_camera_imu the prediction last used
        self._native = _Native()

    @classmethod
    def continuing(cls, saved: SavedMap3D, T_world_camera: NDArray[np.float64], config: MapperConfig | None = None,
                   *, imu: ImuSamples | None = None) -> Mapper3D:
        """A mapper that goes on with a saved map (:mod:`lidarslam.depth3d.mapfile`) in a new capture whose first
        frame was localized at ``T_world_camera`` (4, 4, the map's frame; e.g. by
        :class:`lidarslam.depth3d.relocalize.Relocalizer`). The saved keyframes and edges are the start of its
        graph, so loops between the sessions close and optimise one map; new keyframes are session
        ``saved.sessions``. The saved edges are re-expressed at the saved poses (:func:`keyframes.rebased_edges`:
        the final refinement moved the keyframes off them, and the first loop would pull the map back).
        ``config``: the map's own by default (its voxels made the saved clouds)."""
        mapper = cls(config or saved.mapper_config(), imu=imu)
        mapper.keyframes = [dataclasses.replace(kf) for kf in saved.keyframes]  # the saved map's poses stay there
        mapper.edges = keyframes.rebased_edges(list(saved.edges), mapper.keyframes)
        mapper.session = saved.sessions
        mapper.session_start = mapper.local_map_end = len(mapper.keyframes)
        mapper.start_pose = np.asarray(T_world_camera, dtype=np.float64).copy()
        return mapper

    # -- pickling: drop the native handles ---------------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_native"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        if state["config"].mode == "seed":  # a checkpoint from before the seed mode had its own class
            self.__class__ = SeedMapper3D  # type: ignore[assignment]
            self.__setstate__(state)
            return
        # a checkpoint from before these fields: loops were verified at once, the map held every keyframe
        state.setdefault("loop_queue", [])
        state.setdefault("local_map_end", len(state["keyframes"]))
        state.setdefault("restarts", 0)
        state.setdefault("prior_rescued", 0)
        state.setdefault("velocity_age_s", 0.0)
        state.setdefault("refined_edges", 0)
        state.setdefault("session", 0)
        state.setdefault("session_start", 0)
        state.setdefault("start_pose", None)
        state.setdefault("gyro_calibrator", GyroCalibrator(GyroCalibrationConfig(enabled=False)))
        state.setdefault("imu_axes", None)
        self.__dict__.update(state)
        self._native = _Native()

    # -- the main loop ----------------------------------------------------------------------------
    def add_frame(self, frame: DepthFrame) -> NDArray[np.float64]:
        """Track one frame and update the map; returns its estimated T_world_camera (4, 4)."""
        self._check_follows(frame)
        source = self._preprocess(frame)  # confidence and range filter, voxel downsample, covariances
        if len(source.points) < self.config.preprocess.min_points:  # too little to register: keep the prediction
            return self._skip(frame, f"frame {frame.index}: {len(source.points)} valid points")
        if not self.keyframes:  # the first frame defines the world
            self._record(frame, np.eye(4), lost=False)
            self._add_keyframe(frame, np.eye(4))
            return np.eye(4)
        if self.start_pose is not None:  # a continued map: the first frame starts where it was localized
            return self._start_session(frame, source)
        T_pred, gyro, inertial = self._predict(frame.stamp)  # gyro rotation, inertial or constant velocity
        tracked = self._track(source, T_pred, frame.stamp, gyro=gyro, accel=inertial is not None)  # to the map
        T = self._estimate(source, tracked, T_pred, frame.stamp, gyro=gyro, inertial=inertial)  # and the prior
        self._check_gyro(frame.stamp, source, T, tracked)
        self._update_motion(T, T_pred, inertial, frame.stamp, lost=tracked.lost)  # inertial, averaged velocity
        self._record(frame, T, lost=tracked.lost)
        self._update_map(frame, T, tracked)  # a keyframe now and then, a loop candidate verified
        return T

    def _track(self, source: Prepared, T_pred: NDArray[np.float64], stamp: float, *, gyro: bool,
               accel: bool) -> _Tracking:
        """The frame registered to the local map from the prediction; if not trusted, again against a refreshed
        local map, then by GICP with the prior inside, then against more of the map (re-localisation)."""
        result = self._register_local(source, T_pred)  # frame to local map
        lost = relocalizing = rescued = False
        ok = self._trusted(result, T_pred)  # judged once per result taken
        if not ok and self.local_map_end < len(self.keyframes):
            self.local_map_end = len(self.keyframes)  # the local map lagged: refresh it, try again
            result = self._register_local(source, T_pred)
            ok = self._trusted(result, T_pred)
        free = result
        if not ok:  # GICP alone ran off: GICP with the prior inside, from the prediction
            rescue = self._rescue_with_prior(source, T_pred, stamp, gyro=gyro, accel=accel)
            if rescue is not None and self._trusted(rescue, T_pred):
                result, rescued, ok = rescue, True, True
                self.relocalized += 1
                self.prior_rescued += 1
        if not ok:  # lost: re-localise against more of the map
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
        return _Tracking(result, free, lost, relocalizing, rescued, restart)

    def _estimate(self, source: Prepared, tracked: _Tracking, T_pred: NDArray[np.float64], stamp: float, *,
                  gyro: bool, inertial: InertialStep | None) -> NDArray[np.float64]:
        """The frame's pose: the registration weighed against the motion prior (gyro rotation, inertial
        translation), refined by GICP with the prior inside, held at the prediction where the depth leaves it free."""
        t, result = tracked, tracked.result
        accel = inertial is not None
        if t.lost or t.restart:
            T = T_pred
        elif t.rescued:  # the prior is inside already
            T = result.T_target_source
        else:
            T = self._fuse_prior(result, T_pred, stamp, gyro=gyro, accel=accel)
        if not t.lost and not t.relocalizing and not t.rescued:  # the prior inside GICP, at the fused pose
            T = self._refine_with_prior(source, T, T_pred, stamp, gyro=gyro, accel=accel, free=result)
        informed = inertial is not None or self.velocity_age_s >= self.config.motion.cv_warmup_s
        if not t.lost and not t.restart and informed:  # along what the depth leaves free the prediction holds
            hessian = result.hessian if result.hessian is not None else t.free.hessian
            T = tracking.hold_degenerate(T, T_pred, hessian, self.config.tracking.degenerate_ratio)
        return T

    def _update_map(self, frame: DepthFrame, T: NDArray[np.float64], tracked: _Tracking) -> None:
        """A tracked frame that moved far enough from the last keyframe (or restarts tracking) becomes one, its
        old neighbours queued as loop candidates; then at most one candidate is verified (a frame's budget)."""
        if tracked.lost:
            return
        if tracked.restart or keyframes.is_keyframe(self.config.keyframes, self.keyframes[-1].T_world_camera, T):
            self._add_keyframe(frame, T)
            # old keyframes near the new one, verified later, one a frame
            keyframes.queue_loop_candidates(self.loop_queue, self.keyframes, self.config.loop)
        if not tracked.relocalizing:  # a frame's budget: tracking, then at most one loop candidate
            self._verify_next_loop()  # coarse check, fine ICP; an accepted loop optimises the pose graph

    def finish(self) -> int:
        """After the last frame: the final refinement of all keyframes (:mod:`lidarslam.depth3d.refine`; by default
        only for a run without inertial samples), which moves them and the frames anchored to them; returns the
        number of pair edges used (0: not run)."""
        had_imu = self.imu is not None and len(self.imu.stamps) > 0
        if len(self.keyframes) < 3 or not should_refine(self.config.refine, had_imu=had_imu):
            return 0
        poses, edges = refine_keyframes(self.keyframes, self._registration(), self.config.refine)
        for kf, T in zip(self.keyframes, poses, strict=True):
            kf.T_world_camera = T
        self._native.local_map = None  # rebuilt from the refined poses, should frames follow
        if self._native.loops is not None:
            self._native.loops.poses_moved()
        self.refined_edges = edges
        return edges

    def saved_map(self) -> SavedMap3D:
        """The map of the run (after :meth:`finish`), to save and load back: its keyframes at their optimised
        poses and its graph."""
        if not self.keyframes:
            raise DepthError("no keyframes: no map to save (the seed mode keeps none)")
        keyframes = tuple(dataclasses.replace(kf) for kf in self.keyframes)  # poses the mapper moves stay here
        return SavedMap3D(config_to_dict(self.config), keyframes, tuple(self.edges))

    # -- steps: preprocessing (lidarslam.depth3d.preprocess) ------------------------------------------
    def _stride(self, frame: DepthFrame) -> int:
        return preprocess.frame_stride(frame, self.config.preprocess)

    def _points(self, frame: DepthFrame, stride: int) -> NDArray[np.float64]:
        """The frame's valid points (N, 3), camera frame, back-projected along cached per-pixel rays."""
        return preprocess.frame_points(frame, self.config.preprocess, stride, self._native.rays)

    def _preprocess(self, frame: DepthFrame) -> Prepared:
        """The tracking source (:func:`preprocess.tracking_source`): voxel-averaged points with covariances."""
        since_last_s = frame.stamp - self.stamps[-1] if self.stamps else None
        return preprocess.tracking_source(frame, self.config.preprocess, self._registration(), self._native.rays,
                                          since_last_s=since_last_s)

    # -- steps: the frames' record ------------------------------------------------------------------
    def _pose(self, k: int) -> NDArray[np.float64]:
        return self.keyframes[self.anchors[k]].T_world_camera @ self.T_anchor_frame[k]

    def _lost_run(self) -> int:
        """How many of the latest frames were lost in a row."""
        run = 0
        while run < len(self.lost) and self.lost[-1 - run]:
            run += 1
        return run

    def _since_tracked(self, stamp: float) -> float:
        """Seconds from the last tracked frame to ``stamp``."""
        return stamp - self.stamps[self._last_tracked()]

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
        if self.start_pose is not None:  # a continued map's session has not started: nothing to predict from
            return self.start_pose.copy()
        T, _, _ = self._predict(frame.stamp)  # the velocity is held
        self._record(frame, T, lost=True)
        return T

    # -- steps: prediction and the motion prior (lidarslam.depth3d.tracking) --------------------------
    def _predict(self, stamp: float) -> tuple[NDArray[np.float64], bool, InertialStep | None]:
        """T_world_camera (4, 4) predicted at ``stamp`` from the last tracked frame (:func:`tracking.predict`),
        whether the rotation came from the gyro, and the inertial step (None without one)."""
        base = self._last_tracked()
        return tracking.predict(self.config.motion, self._calibrated_imu(), self._pose(base), self.stamps[base], stamp,
                                velocity=self.velocity, v_world=self.v_world, mean_force=self.mean_force)

    def _check_gyro(self, stamp: float, source: Prepared, T: NDArray[np.float64], tracked: _Tracking) -> None:
        """The raw gyro beside the depth alone (:mod:`lidarslam.depth3d.gyro_calibration`): a window of freely
        tracked frames closes with the frame registered to its first (GICP, frame to frame: neither the map nor the
        fused poses, which the gyro's prior shaped, enter the depth's rotation)."""
        cal = self.gyro_calibrator
        if not cal.config.enabled or self.imu is None:
            return
        free = not (tracked.lost or tracked.relocalizing or tracked.rescued or tracked.restart)
        cal.step(stamp, free, self.imu)
        if not free:
            return
        if cal.due(stamp) and cal.start_pose is not None and cal.start_points is not None:
            reg = self._pair_registration()
            T_init = se3_inverse(cal.start_pose) @ T
            got = reg.align(reg.prepare(cal.start_points, as_target=True), source, T_init)
            ok = tracking.trusted(self.config.tracking, got, T_init)
            cal.close(stamp, got.T_target_source[:3, :3] if ok else None, self.imu,
                      self.config.motion.gyro_sigma_deg_per_s)
        if cal.start_stamp is None:
            cal.open(stamp, T, source.points)

    def _motion(self) -> MotionConfig:
        """The motion prior's config: while a gyro calibration is applied, the gyro's sigma grows by the calibration's
        own standard error (a rate, :attr:`GyroFit.change_sigma_deg_s`), the two added in quadrature."""
        fit = self.gyro_calibrator.fit
        c = self.config.motion
        if fit is None or not fit.applied:
            return c
        return dataclasses.replace(c, gyro_sigma_deg_per_s=float(np.hypot(c.gyro_sigma_deg_per_s,
                                                                           fit.change_sigma_deg_s)))

    def _calibrated_imu(self) -> ImuSamples | None:
        """The IMU samples with the gyro calibration applied (the same object while none is), cached per samples
        and fit."""
        imu, fit, out = self._native.calibrated
        if imu is not self.imu or fit is not self.gyro_calibrator.fit:
            out = self.gyro_calibrator.calibrated(self.imu)
            self._native.calibrated = (self.imu, self.gyro_calibrator.fit, out)
        if out is not None:
            used = self.imu_axes
            if used is not None and rotation_angle(used.T @ out.R_camera_imu) > np.radians(AXES_RESET_DEG):
                self.mean_force = self.v_world = None  # the accelerometer's axes turned: its gravity starts again
            self.imu_axes = out.R_camera_imu
        return out

    def _update_motion(self, T: NDArray[np.float64], T_pred: NDArray[np.float64], inertial: InertialStep | None,
                       stamp: float, *, lost: bool) -> None:
        """After a frame at T (4, 4) predicted at T_pred: with an inertial step and tracked, the world velocity
        corrected by the innovation (:func:`tracking.corrected_velocity`); the averaged body velocity
        (:func:`tracking.averaged_velocity`, held while lost)."""
        base = self._last_tracked()
        dt = stamp - self.stamps[base]
        if inertial is not None and not lost:
            self.v_world = tracking.corrected_velocity(self.config.motion, inertial, T, T_pred, dt)
            self.mean_force = inertial.mean_force_world
        self.velocity, self.velocity_age_s = tracking.averaged_velocity(
            self.config.motion, self.velocity, self.velocity_age_s, self._pose(base), T, dt, lost=lost)

    def _prior_info(self, dt: float, *, gyro: bool, accel: bool,
                    free: RegistrationResult | None = None) -> NDArray[np.float64]:
        """(6, 6) information of the prediction ``dt`` s ahead (:func:`tracking.prior_info`)."""
        return tracking.prior_info(self._motion(), dt, self.velocity_age_s, gyro=gyro, accel=accel, free=free)

    def _fuse_prior(self, result: RegistrationResult, T_pred: NDArray[np.float64], stamp: float, *,
                    gyro: bool, accel: bool) -> NDArray[np.float64]:
        """The registration weighed against the prediction by their information (:func:`tracking.fuse_prior`)."""
        return tracking.fuse_prior(self._motion(), result, T_pred, self._since_tracked(stamp),
                                   self.velocity_age_s, gyro=gyro, accel=accel)

    def _prior_gicp(self, source: Prepared, T: NDArray[np.float64], T_pred: NDArray[np.float64], stamp: float, *,
                    gyro: bool, accel: bool, iterations: int,
                    free: RegistrationResult | None = None) -> tuple[NDArray[np.float64], float] | None:
        """GICP with the prior inside against the local map from ``T`` (:func:`tracking.prior_gicp`)."""
        return tracking.prior_gicp(self._motion(), self._registration(), self._native.local_map, source, T,
                                   T_pred, self._since_tracked(stamp), self.velocity_age_s, gyro=gyro, accel=accel,
                                   iterations=iterations,
                                   max_correspondence_m=self.config.registration.max_correspondence_m,
                                   cache=self._native.extra, free=free)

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
        :func:`tracking.prior_gicp`)."""
        n = self.config.tracking.prior_rescue_iterations
        out = self._prior_gicp(source, T_pred, T_pred, stamp, gyro=gyro, accel=accel, iterations=n) if n > 0 else None
        if out is None:
            return None
        T, fitness = out
        return RegistrationResult(T, fitness, n, True, "prior-gicp", None)

    # -- steps: registration against the map -------------------------------------------------------
    def _registration(self) -> Registration:
        if self._native.registration is None:
            self._native.registration = make_registration(self.config.registration)
        return self._native.registration

    def _pair_registration(self) -> Registration:
        """The gyro check's frame-to-frame registration: the tracking's, converged 10 times tighter (its stop at
        steps under 0.1 deg leaves a window's rotation that much toward the guess, which the gyro's prior shaped:
        a 3 deg/s bias read as 2.5-2.9)."""
        if "pair_registration" not in self._native.extra:
            c = self.config.registration
            tight = dataclasses.replace(c, rotation_epsilon_rad=0.1 * c.rotation_epsilon_rad,
                                        translation_epsilon_m=0.1 * c.translation_epsilon_m)
            self._native.extra["pair_registration"] = make_registration(tight)
        reg: Registration = self._native.extra["pair_registration"]
        return reg

    def _register_local(self, source: Prepared, T_pred: NDArray[np.float64]) -> RegistrationResult:
        """Against the last ``local_map_size`` keyframes before ``local_map_end``, which moves to the newest keyframe
        once ``local_map_every`` have been added (or when a frame does not fit: see add_frame); it is state, so a
        resumed mapper rebuilds the same map. The merged keyframes (:func:`keyframe_target`) are rebuilt only when
        the window of keyframes changes (a new keyframe, an optimised graph)."""
        c = self.config.keyframes
        n = len(self.keyframes)
        if self.local_map_end == 0 or n - self.local_map_end >= max(1, c.local_map_every):
            self.local_map_end = n
        end = self.local_map_end
        ids = list(range(max(self.session_start, end - c.local_map_size), end))
        key = tuple(ids)
        if self._native.local_map is None or self._native.local_map_key != key:
            self._native.local_map = keyframe_target(self._registration(), self.keyframes, ids, c.target_voxel_m)
            self._native.local_map_key = key
        res = self._registration().align(self._native.local_map, source, T_pred)
        self._native.extra["last"] = res
        return res

    def _trusted(self, result: RegistrationResult, T_pred: NDArray[np.float64], *, relaxed: bool = False) -> bool:
        """Whether the registration can be taken (:func:`tracking.trusted`)."""
        return tracking.trusted(self.config.tracking, result, T_pred, relaxed=relaxed)

    def _relocalize(self, source: Prepared, T_pred: NDArray[np.float64]) -> RegistrationResult:
        """Against the keyframes nearest the prediction (:func:`tracking.relocalize`)."""
        return tracking.relocalize(self.config.tracking, self._registration(), self.keyframes, source, T_pred,
                                   self.config.keyframes.target_voxel_m)

    # -- steps: keyframes, loops, the pose graph (lidarslam.depth3d.keyframes) -------------------------
    def _add_keyframe(self, frame: DepthFrame, T: NDArray[np.float64], *, link: int | None = None) -> None:
        """Keep ``frame`` at T_world_camera ``T`` as a keyframe, joined to the previous one by an odometry edge (or
        to keyframe ``link`` by a loop edge: a new session's first keyframe, registered to the saved map)."""
        c = self.config
        stride = self._stride(frame)
        dense = self._points(frame, stride)
        if link is not None:
            T_link = self.keyframes[link].T_world_camera
            self.edges.append(keyframes.session_edge(c.loop, link, len(self.keyframes), T_link, T))
        elif self.keyframes:
            prev = len(self.keyframes) - 1
            T_prev = self.keyframes[prev].T_world_camera
            self.edges.append(keyframes.odometry_edge(c.loop, prev, len(self.keyframes), T_prev, T))
        self.keyframes.append(keyframes.new_keyframe(frame, T, dense, stride, preprocess=c.preprocess,
                                                     keyframes=c.keyframes, map_config=c.map,
                                                     session=self.session))
        # this frame is the new keyframe's origin
        if self.anchors and self.frame_indices[-1] == frame.index:
            self.anchors[-1] = len(self.keyframes) - 1
            self.T_anchor_frame[-1] = np.eye(4)

    def _start_session(self, frame: DepthFrame, source: Prepared) -> NDArray[np.float64]:
        """A continued map's first frame: registered from its localized pose against the saved keyframes nearest
        it (as re-localisation does), kept there when trusted (else at the localized pose), the session's first
        keyframe, joined to the nearest saved keyframe."""
        T_start, self.start_pose = self.start_pose, None
        assert T_start is not None
        fit = self._relocalize(source, T_start)
        T = orthonormalized(fit.T_target_source) if self._trusted(fit, T_start, relaxed=True) else T_start
        self._record(frame, T, lost=False)
        self._add_keyframe(frame, T, link=keyframes.nearest_keyframe(self.keyframes[:self.session_start], T))
        self.local_map_end = len(self.keyframes)
        return T

    def _verify_next_loop(self) -> None:
        """Verify the oldest queued candidate; an accepted loop adds its edge and optimises the graph."""
        if not self.loop_queue:
            return
        if self._native.loops is None:
            self._native.loops = LoopVerifier(self._registration(), self.config.loop,
                                              self.config.keyframes.target_voxel_m)
        edge, self.loop_queue = keyframes.verify_next_loop(self.loop_queue, self.keyframes, self._native.loops)
        if edge is None:
            return
        self.edges.append(edge)
        self.loops += 1
        keyframes.optimize_keyframes(self.keyframes, self.edges)
        self._native.local_map = None  # the local map is rebuilt from the optimised poses
        self._native.loops.poses_moved()

    # -- results ----------------------------------------------------------------------------------
    def trajectory(self) -> Trajectory:
        """T_world_camera of every tracked frame, at the frames' own stamps (optimised keyframes applied)."""
        poses = np.stack([self._pose(k) for k in range(len(self.stamps))]) if self.stamps else np.zeros((0, 4, 4))
        return Trajectory(np.array(self.stamps, dtype=np.float64), poses)

    def stats(self) -> MapperStats:
        return MapperStats(len(self.stamps), len(self.keyframes), int(sum(self.lost)), len(self.skipped),
                           self.relocalized, self.loops, tuple(self.skipped), self.restarts)

    def map_points(self, *, filtered: bool = True,
                   keyframe_poses: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """The global map (M, 3) metres: keyframe points at their optimised poses (or at ``keyframe_poses``
        (K, 4, 4), one T_world_camera a keyframe: a reference's), averaged per voxel, then statistical and
        radius outlier removal (``filtered``)."""
        c = self.config.map
        if not self.keyframes:
            return np.zeros((0, 3))
        if keyframe_poses is None:
            keyframe_poses = np.stack([kf.T_world_camera for kf in self.keyframes])
        if len(keyframe_poses) != len(self.keyframes):
            raise DepthError(f"{len(keyframe_poses)} keyframe poses for {len(self.keyframes)} keyframes")
        return keyframes.global_map(self.keyframes, keyframe_poses, c, filtered=filtered)

    def mesh(self) -> Any:
        """A TSDF mesh (open3d TriangleMesh) fused from the keyframes' depth at their optimised poses."""
        if not self.keyframes:
            raise DepthError("a TSDF mesh needs keyframes: run the default mode on at least one frame")
        return tsdf_mesh(self.keyframes, self.config.map, self.config.preprocess.max_depth_m)
