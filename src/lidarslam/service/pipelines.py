"""The session's pipeline: stored frames in, poses out, maps on request.

:class:`SessionPipeline` wraps :class:`lidarslam.slam2d.pipeline.Slam2D` (kind ``lidar2d``) or
:class:`lidarslam.depth3d.mapper.Mapper3D` (kind ``depth``) with the conversion from the stored frame
encodings of :mod:`lidarslam.service.codec`. It pickles (the worker's checkpoint) and, being fed the same frames
in the same order, reaches the same state: the pipelines are deterministic.
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ConfigError, LidarSlamError, ServiceError
from lidarslam.geometry import SE2
from lidarslam.service.codec import (
    DEPTH_ENCODING,
    SCAN_ENCODING,
    UploadError,
    check_finite,
    check_intrinsics,
    check_rotation_matrix,
    decode_depth,
    decode_scan,
)
from lidarslam.service.config_bounds import check_config, check_grid_cells
from lidarslam.service.in_map import BaseMap, core_in_map
from lidarslam.service.live_map import LiveMapTracker, MapDelta

KINDS = ("lidar2d", "depth")
log = logging.getLogger("lidarslam.worker")
SKIP_ENCODING = "skip"


def se2_to_matrix4(T: SE2) -> NDArray[np.float64]:
    """An SE(2) pose as a (4, 4) SE(3) matrix in the z = 0 plane."""
    out = np.eye(4)
    c, s = math.cos(T.theta), math.sin(T.theta)
    out[:2, :2] = [[c, -s], [s, c]]
    out[0, 3], out[1, 3] = T.x, T.y
    return out


def validate_params(kind: str, params: dict[str, Any], *, max_beams: int, max_pixels: int) -> dict[str, Any]:
    """Check the sensor parameters of a new session; returns them normalised. Raises UploadError (422)."""
    if kind == "lidar2d":
        out: dict[str, Any] = {}
        angles = params.get("angles")
        if angles is not None:
            if not isinstance(angles, list) or not 0 < len(angles) <= max_beams:
                raise UploadError(f"angles must be a list of 1..{max_beams} radians", 422, "angles")
            vals = [check_finite(a, "angles") for a in angles]
            out["angles"] = vals
        elif params.get("angle_min") is not None:
            n = params.get("beam_count")
            if isinstance(n, bool) or not isinstance(n, int) or not 0 < n <= max_beams:
                raise UploadError(f"beam_count must be an integer in 1..{max_beams}", 422, "beam_count")
            amin = check_finite(params["angle_min"], "angle_min")
            inc = check_finite(params.get("angle_increment"), "angle_increment")
            if inc == 0 or abs(amin) > 4 * math.pi or abs(amin + inc * n) > 4 * math.pi:
                raise UploadError("angle_min/angle_increment must span a field of view within ±4π", 422, "angles")
            out.update(angle_min=amin, angle_increment=inc, beam_count=n)
        rmin = check_finite(params.get("range_min", 0.0), "range_min")
        rmax = check_finite(params.get("range_max", 1000.0), "range_max")
        if not 0 <= rmin < rmax:
            raise UploadError(f"range_min {rmin} and range_max {rmax} must satisfy 0 <= min < max", 422, "range_max")
        out.update(range_min=rmin, range_max=rmax)
        tbl = params.get("T_base_laser")
        if tbl is not None:
            if not isinstance(tbl, list) or len(tbl) != 3:
                raise UploadError("T_base_laser must be [x, y, theta]", 422, "T_base_laser")
            out["T_base_laser"] = [check_finite(v, "T_base_laser") for v in tbl]
    elif kind == "depth":
        out = {}
        w, h = params.get("width"), params.get("height")
        if w is not None or h is not None:
            if any(isinstance(v, bool) or not isinstance(v, int) for v in (w, h)):
                raise UploadError("width and height must be integers", 422, "width")
            assert isinstance(w, int) and isinstance(h, int)
            if w < 2 or h < 2 or w * h > max_pixels:
                raise UploadError(f"image {w}x{h} must be at least 2x2 and at most {max_pixels} pixels", 422, "width")
            out.update(width=w, height=h)
        if params.get("intrinsics") is not None:
            out["intrinsics"] = list(check_intrinsics(params["intrinsics"], out.get("width", 0), out.get("height", 0)))
        if params.get("R_camera_imu") is not None:
            out["R_camera_imu"] = check_rotation_matrix(params["R_camera_imu"], "R_camera_imu")
        sign = params.get("imu_accel_sign")
        if sign is not None:
            if isinstance(sign, bool) or sign not in (-1, 1):
                raise UploadError(f"imu_accel_sign must be -1 or 1, got {sign!r}", 422, "imu_accel_sign")
            out["imu_accel_sign"] = int(sign)
    else:
        raise UploadError(f"kind must be one of {list(KINDS)}, got {kind!r}", 422, "kind")
    rate = params.get("rate_hz")
    if rate is not None:
        r = check_finite(rate, "rate_hz")
        if not 0 < r <= 1000:
            raise UploadError("rate_hz must be in (0, 1000]", 422, "rate_hz")
        out["rate_hz"] = r
    config = params.get("config")
    if config is not None:
        out["config"] = check_config(kind, config)
    return out


class SessionPipeline:
    """One session's mapping state; ``add(encoding, payload)`` returns the frame's (4, 4) T_world_sensor.

    ``base``: the map a session was created in (:mod:`lidarslam.service.in_map`): its core localizes in it or
    continues it instead of mapping from nothing."""

    def __init__(self, kind: str, params: dict[str, Any], base: BaseMap | None = None) -> None:
        self.kind = kind
        self.params = params
        self.frames = 0
        self.detail: dict[str, Any] | None = None  # the newest frame's localization, in a localize session
        config = params.get("config") or {}
        try:
            if kind == "lidar2d":
                from lidarslam.slam2d.config import Slam2DConfig
                from lidarslam.slam2d.pipeline import Slam2D

                if base is not None:
                    self.core: Any = core_in_map(kind, base, params.get("config"))
                else:
                    self.core = Slam2D(Slam2DConfig.from_dict(config, source="session config"))
                if "angles" in params:
                    self._angles: NDArray[np.float64] | None = np.asarray(params["angles"], dtype=np.float64)
                elif "angle_min" in params:
                    n = int(params["beam_count"])
                    self._angles = params["angle_min"] + params["angle_increment"] * np.arange(n, dtype=np.float64)
                else:
                    self._angles = None
            elif kind == "depth":
                from lidarslam.depth3d.config import config_from_dict
                from lidarslam.depth3d.mapper import Mapper3D

                if base is not None:
                    self.core = core_in_map(kind, base, params.get("config"))
                else:
                    cfg = config_from_dict(config)
                    if "imu_accel_sign" in params:  # the phone's accelerometer convention
                        cfg = replace(cfg, motion=replace(cfg.motion, accel_sign=float(params["imu_accel_sign"])))
                    self.core = Mapper3D(cfg)
            else:
                raise ServiceError(f"unknown session kind {kind!r}")
        except ConfigError as err:
            raise UploadError(f"config: {err}", 422, "config") from err
        self.live = LiveMapTracker(kind)

    def __setstate__(self, state: dict[str, Any]) -> None:
        state.setdefault("detail", None)
        self.__dict__.update(state)
        if "live" not in state:  # a checkpoint from before live maps: the next delta is the whole map
            self.live = LiveMapTracker(self.kind)
            core = self.core
            self.live.recorded = len(core.scan_stamps if self.kind == "lidar2d" else core.stamps)
            self.live.seqs = list(range(self.live.recorded))
            self.live.full_due = True

    def prepare(self) -> None:
        """Build now what the core would build on its next frame and is slow (a depth session in a map: its
        relocalization map, 12 s for stray-office-a's 480,000 points), so that it never counts against a
        frame's time budget (the worker calls this after building or restoring a pipeline)."""
        prepare = getattr(self.core, "prepare", None)
        if prepare is not None:
            prepare()

    # ---------------------------------------------------------------- frames
    def add(self, encoding: str, payload: bytes, *, seq: int | None = None) -> tuple[float, NDArray[np.float64] | None]:
        """Feed one stored frame (its sequence number ``seq``); returns (stamp, (4, 4) pose), the pose None for a
        frame not localized in a session's map (``detail`` says why). Raises LidarSlamError on an unusable frame.
        What the map gained waits in :meth:`take_map_delta`."""
        seq = self.frames if seq is None else seq
        self.detail = None
        try:
            stamp, pose = self._add(encoding, payload)
        except Exception:
            self._track(seq, None)
            raise
        self._track(seq, pose)
        return stamp, pose

    def _track(self, seq: int, pose: NDArray[np.float64] | None) -> None:
        try:
            self.live.after_frame(self.core, seq, pose)
        except Exception:  # the live map must never cost a frame its pose: send the whole map next time
            log.exception("live map of frame %d failed; the next update is a full one", seq)
            self.live.full_due = True

    def take_map_delta(self) -> MapDelta | None:
        """The map's change since the last call (None when no frame was added since, or it failed)."""
        try:
            return self.live.take(self.core)
        except Exception:
            log.exception("live map delta failed; clients keep the map they have")
            self.live.drop_pending()
            return None

    def _add(self, encoding: str, payload: bytes) -> tuple[float, NDArray[np.float64] | None]:
        if encoding == SKIP_ENCODING:  # the client declared this seq lost: nothing reaches the pipeline
            raise ServiceError("skipped: the client declared this frame lost")
        self.frames += 1
        if self.kind == "lidar2d":
            if encoding != SCAN_ENCODING:
                raise ServiceError(f"lidar2d session got a frame encoded as {encoding!r}")
            return self._add_scan(payload)
        if encoding != DEPTH_ENCODING:
            raise ServiceError(f"depth session got a frame encoded as {encoding!r}")
        return self._add_depth(payload)

    def _add_scan(self, payload: bytes) -> tuple[float, NDArray[np.float64] | None]:
        from lidarslam.types import LaserScan

        up = decode_scan(payload)
        if up.angles is not None:
            angles = up.angles.astype(np.float64)
        elif self._angles is not None and self._angles.size == up.ranges.size:
            angles = self._angles
        else:
            raise ServiceError(f"scan seq {up.seq}: {up.ranges.size} ranges but no matching beam angles")
        tbl = self.params.get("T_base_laser")
        scan = LaserScan(
            ranges=up.ranges.astype(np.float64),
            angles=angles,
            stamp=up.stamp,
            range_min=float(self.params.get("range_min", 0.0)),
            range_max=float(self.params.get("range_max", 1000.0)),
            odom=SE2(*up.odom) if up.odom is not None else None,
            T_base_laser=SE2(*tbl) if tbl is not None else SE2.identity(),
        )
        pose = self.core.add_scan(scan)
        if hasattr(self.core, "detail"):  # a session localizing in a map
            self.detail = self.core.detail()
        return up.stamp, None if pose is None else se2_to_matrix4(pose)

    def _add_depth(self, payload: bytes) -> tuple[float, NDArray[np.float64] | None]:
        from lidarslam.types.depth import DepthFrame, ImuSamples

        up = decode_depth(payload)
        if up.imu is not None and len(up.imu.stamps):  # the samples since the last frame, before the frame
            R = np.asarray(self.params.get("R_camera_imu", np.eye(3).ravel().tolist()), dtype=np.float64)
            self.core.add_imu(ImuSamples(up.imu.stamps, up.imu.accel, up.imu.gyro, R.reshape(3, 3)))
        intr = up.intrinsics or self.params.get("intrinsics")
        if intr is None:
            raise ServiceError(f"depth seq {up.seq}: no intrinsics in the frame or the session")
        fx, fy, cx, cy = intr
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        frame = DepthFrame(
            depth=up.depth_m(),
            K=K,
            stamp=up.stamp,
            index=up.seq,
            confidence=up.confidence,
            T_world_camera=up.pose,
            source="upload",
        )
        found = self.core.add_frame(frame)
        if hasattr(self.core, "detail"):  # a session localizing in a map
            self.detail = self.core.detail()
        return up.stamp, None if found is None else np.asarray(found, dtype=np.float64)

    # ---------------------------------------------------------------- outputs
    def trajectory(self) -> Any:
        """The current best trajectory (a ``Trajectory``; after loop closure where the pipeline has it)."""
        return self.core.trajectory()

    def map_points(self) -> NDArray[np.float64]:
        """The map as (N, 3) points, metres (2D maps at z = 0)."""
        if self.kind == "lidar2d":
            pts = np.asarray(self.core.point_map(), dtype=np.float64).reshape(-1, 2)
            return np.column_stack((pts, np.zeros(len(pts))))
        return np.asarray(self.core.map_points(), dtype=np.float64).reshape(-1, 3)

    def occupancy_grid(self) -> Any:
        """The 2D map's occupancy grid; UploadError 413 when it would hold more than MAX_GRID_CELLS cells (its
        extent: the beam end points within grid.max_range_m of the trajectory, as the grid clips them)."""
        if self.kind != "lidar2d":
            raise UploadError("occupancy grids exist for lidar2d sessions only", 404)
        grid = self.core.config.grid
        try:
            xy = np.asarray(self.core.trajectory().positions, dtype=np.float64)[:, :2]
        except LidarSlamError:  # nothing mapped yet: the grid says so itself
            xy = np.zeros((0, 2))
        if len(xy):
            pts = np.asarray(self.core.point_map(), dtype=np.float64).reshape(-1, 2)
            reach_lo, reach_hi = xy.min(axis=0) - grid.max_range_m, xy.max(axis=0) + grid.max_range_m
            if len(pts):
                pts = pts[np.all((pts >= reach_lo) & (pts <= reach_hi), axis=1)]
            both = np.vstack([xy, pts])
            extent = both.max(axis=0) - both.min(axis=0) + 2 * grid.margin_m
            check_grid_cells((float(extent[0]), float(extent[1])), grid.resolution_m)
        return self.core.occupancy_grid()

    def mesh(self) -> Any:
        if self.kind != "depth":
            raise UploadError("meshes exist for depth sessions only", 404)
        return self.core.mesh()


class PipelineUnavailableError(ServiceError):
    """The pipeline's module is not installed (yet): frames stay pending until a worker that has it runs."""


def new_pipeline(kind: str, params: dict[str, Any], base: BaseMap | None = None) -> SessionPipeline:
    """A fresh pipeline (in the map ``base`` when given); wraps unexpected pipeline construction errors."""
    try:
        return SessionPipeline(kind, params, base)
    except ModuleNotFoundError as err:
        raise PipelineUnavailableError(f"the {kind} pipeline is not available in this installation: {err}") from err
    except UploadError:
        raise
    except LidarSlamError as err:
        raise UploadError(f"cannot build the {kind} pipeline: {err}", 422, "config") from err


def warm_up_pipelines() -> None:
    """Import every pipeline and compile the 2D kernels before the first frame: on a cold start that takes
    seconds, which the first live frames would otherwise wait for."""
    for kind in KINDS:
        try:
            SessionPipeline(kind, {})
        except (ImportError, LidarSlamError):
            continue  # that pipeline is unavailable: its sessions wait (PipelineUnavailableError)
    try:
        from lidarslam.slam2d._kernels import warm_up
    except ImportError:
        return
    warm_up()
