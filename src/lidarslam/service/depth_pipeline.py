"""The pipeline of a depth session (kind ``depth``): its session parameters, its core
(:class:`lidarslam.depth3d.mapper.Mapper3D`, or a core in a saved map), its stored frames (layout ``lsdp-v1``)
read into :class:`lidarslam.types.depth.DepthFrame` (and their inertial samples into ``ImuSamples``), its map
points and mesh."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ServiceError
from lidarslam.service.codec import DEPTH_ENCODING, UploadError, check_intrinsics, check_rotation_matrix, decode_depth
from lidarslam.service.in_map import BaseMap, core_in_map
from lidarslam.service.live_map import DepthLiveMap
from lidarslam.service.pipeline_base import FramePipeline


# -------------------------------------------------------------------- session parameters
def _image_size(params: dict[str, Any], max_pixels: int) -> dict[str, Any]:
    """width and height, both or neither: integers, at least 2x2, at most ``max_pixels``."""
    w, h = params.get("width"), params.get("height")
    if w is None and h is None:
        return {}
    if any(isinstance(v, bool) or not isinstance(v, int) for v in (w, h)):
        raise UploadError("width and height must be integers", 422, "width")
    assert isinstance(w, int) and isinstance(h, int)
    if w < 2 or h < 2 or w * h > max_pixels:
        raise UploadError(f"image {w}x{h} must be at least 2x2 and at most {max_pixels} pixels", 422, "width")
    return {"width": w, "height": h}


def check_depth_params(params: dict[str, Any], *, max_beams: int, max_pixels: int) -> dict[str, Any]:
    """The depth camera parameters of a new session, normalised (image size, intrinsics, the IMU's rotation
    into the camera and accelerometer sign). Raises UploadError (422)."""
    out = _image_size(params, max_pixels)
    if params.get("intrinsics") is not None:
        out["intrinsics"] = list(check_intrinsics(params["intrinsics"], out.get("width", 0), out.get("height", 0)))
    if params.get("R_camera_imu") is not None:
        out["R_camera_imu"] = check_rotation_matrix(params["R_camera_imu"], "R_camera_imu")
    sign = params.get("imu_accel_sign")
    if sign is not None:
        if isinstance(sign, bool) or sign not in (-1, 1):
            raise UploadError(f"imu_accel_sign must be -1 or 1, got {sign!r}", 422, "imu_accel_sign")
        out["imu_accel_sign"] = int(sign)
    return out


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> NDArray[np.float64]:
    """The (3, 3) pinhole matrix K."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _session_K(params: dict[str, Any]) -> NDArray[np.float64] | None:
    """The session's K (None: every frame brings its intrinsics), built once, not per frame."""
    intr = params.get("intrinsics")
    return None if intr is None else intrinsics_matrix(*intr)


# -------------------------------------------------------------------- the pipeline
class DepthPipeline(FramePipeline):
    """A depth session's mapping state (in the map ``base`` when given: its core relocalizes in it or extends
    it). A ConfigError when the session's config does not build a core."""

    KIND = "depth"
    ENCODING = DEPTH_ENCODING
    TRACKER = DepthLiveMap
    check_params = staticmethod(check_depth_params)

    def __init__(self, params: dict[str, Any], base: BaseMap | None = None) -> None:
        from lidarslam.depth3d.config import config_from_dict
        from lidarslam.depth3d.mapper import make_mapper

        self._start(params)
        if base is not None:
            self.core: Any = core_in_map(self.KIND, base, params.get("config"))
        else:
            cfg = config_from_dict(params.get("config") or {})
            if "imu_accel_sign" in params:  # the phone's accelerometer convention
                cfg = replace(cfg, motion=replace(cfg.motion, accel_sign=float(params["imu_accel_sign"])))
            self.core = make_mapper(cfg)
        self._K = _session_K(params)

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        if "_K" not in state:  # a checkpoint from before the session's K was kept
            self._K = _session_K(self.params)

    def _add_payload(self, payload: bytes) -> tuple[float, NDArray[np.float64] | None]:
        from lidarslam.types.depth import DepthFrame, ImuSamples

        up = decode_depth(payload)
        if up.imu is not None and len(up.imu.stamps):  # the samples since the last frame, before the frame
            R = np.asarray(self.params.get("R_camera_imu", np.eye(3).ravel().tolist()), dtype=np.float64)
            self.core.add_imu(ImuSamples(up.imu.stamps, up.imu.accel, up.imu.gyro, R.reshape(3, 3)))
        K = intrinsics_matrix(*up.intrinsics) if up.intrinsics is not None else self._K
        if K is None:
            raise ServiceError(f"depth seq {up.seq}: no intrinsics in the frame or the session")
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
        self._localization()
        return up.stamp, None if found is None else np.asarray(found, dtype=np.float64)

    # ---------------------------------------------------------------- outputs
    def map_points(self) -> NDArray[np.float64]:
        """The map as (N, 3) points, metres."""
        return np.asarray(self.core.map_points(), dtype=np.float64).reshape(-1, 3)

    def mesh(self) -> Any:
        """The mesh the core fuses (its keyframes' depth)."""
        return self.core.mesh()
