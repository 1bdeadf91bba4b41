"""A recorded capture as a session's uploads: the session parameters and each frame's upload, in order.

Shared by ``lidarslam replay`` (which sends them over HTTP) and the archive uploads of the viewer
(:mod:`lidarslam.service.uploads`, which store them directly): a capture dropped on the page maps as the same
capture replayed, frame for frame.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Generator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ReaderError, ServiceError
from lidarslam.service.codec import DepthUpload, ImuChunk, ScanUpload


class UnknownCaptureError(ReaderError):
    """The path is neither a depth capture nor a 2D log the readers know."""


@dataclass(frozen=True)
class LoadedCapture:
    """kind ('lidar2d' | 'depth'), frames (LaserScan or DepthFrame, lazy for depth), the session's creation
    parameters, the capture's ImuSamples (or None) and the reader's format name."""

    kind: str
    frames: Sequence[Any]
    params: dict[str, Any]
    imu: Any
    format: str


def load_capture(path: Path) -> LoadedCapture:
    """Any capture the readers know: a depth capture folder (or depth bag) first, else a 2D log; a ReaderError
    (:class:`UnknownCaptureError` when no reader claims it) or a ServiceError for a capture without frames."""
    from lidarslam.io import depth_registry
    from lidarslam.io import registry as scan_registry

    try:
        depth_format: str | None = depth_registry.detect_format(path)
    except Exception:
        depth_format = None
    if depth_format is not None:
        cap = depth_registry.read_capture(path, format=depth_format)
        frames = cap.frames  # lazy: frames are read from disk as they are sent
        if len(frames) == 0:
            raise ServiceError(f"{path}: the capture has no frames")
        h, w = frames[0].shape
        K = frames[0].K
        intrinsics = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
        depth_params = {"name": cap.name, "width": w, "height": h, "intrinsics": intrinsics}
        return LoadedCapture("depth", frames, depth_params, cap.imu, depth_format)
    try:
        scan_format = scan_registry.detect_format(path)
    except ReaderError as err:
        raise UnknownCaptureError(str(err)) from err
    scans = scan_registry.read_scans(path, format=scan_format)
    params: dict[str, Any] = {
        "name": path.name,
        "range_min": scans[0].range_min,
        "range_max": min(scans[0].range_max, 1000.0),
    }
    first = scans[0].angles
    if all(sc.angles.shape == first.shape and np.array_equal(sc.angles, first) for sc in scans):
        params["angles"] = first.tolist()  # one beam layout: sent once, not with every scan
    T = scans[0].T_base_laser
    if (T.x, T.y, T.theta) != (0.0, 0.0, 0.0):
        params["T_base_laser"] = [T.x, T.y, T.theta]
    if scans[0].time_increment:
        params["time_increment"] = scans[0].time_increment  # the sensor's beam timing, as the log gives it
    return LoadedCapture("lidar2d", scans, params, None, scan_format)


def add_imu_params(params: dict[str, Any], imu: Any) -> None:
    """The session parameters a depth capture's IMU samples need (camera-IMU rotation, accelerometer sign)."""
    params["R_camera_imu"] = np.asarray(imu.R_camera_imu, dtype=np.float64).ravel().tolist()
    if imu.accel_sign is not None:  # the reader knows its device's convention (CoreMotion -1, REP 145 +1)
        params["imu_accel_sign"] = int(imu.accel_sign)


def depth_frame_upload(
    seq: int,
    depth_m: NDArray[Any],
    stamp: float,
    *,
    intrinsics: tuple[float, float, float, float] | None = None,
    confidence: NDArray[Any] | None = None,
    pose: NDArray[Any] | None = None,
    imu: ImuChunk | None = None,
) -> DepthUpload:
    """A depth frame (H, W) metres as an upload: millimetres uint16 (NaN, 0 and negative: no depth) unless some
    depth is beyond 65.5 m (then float32 metres)."""
    d = np.asarray(depth_m, np.float32)
    # Millimetre uint16 halves the upload and is what iPhone/Kinect deliver anyway.
    with np.errstate(invalid="ignore"):
        mm = np.where(np.isfinite(d) & (d > 0), np.round(d * 1000.0), 0.0)
    depth: NDArray[Any] = mm.astype(np.uint16) if float(mm.max(initial=0.0)) < 65535 else d
    return DepthUpload(
        seq,
        float(stamp),
        depth,
        0.001,
        None if confidence is None else np.asarray(confidence, np.uint8),
        intrinsics,
        None if pose is None else np.asarray(pose, np.float64),
        imu,
    )


def frame_upload(capture: LoadedCapture, seq: int, frame: Any, imu: ImuChunk | None = None) -> ScanUpload | DepthUpload:
    """Frame ``seq`` of the capture as its upload (a 2D scan's beam angles only when the session has none)."""
    if capture.kind == "lidar2d":
        odom = tuple(frame.odom.as_vector()) if frame.odom is not None else None
        angles = None if "angles" in capture.params else np.asarray(frame.angles, np.float32)
        return ScanUpload(seq, float(frame.stamp), np.asarray(frame.ranges, np.float32), angles, odom)
    K = frame.K
    return depth_frame_upload(seq, frame.depth, frame.stamp, intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
                              confidence=frame.confidence, imu=imu)  # fmt: skip


def read_ahead(frames: Sequence[Any], depth: int) -> Generator[Any, None, None]:
    """The frames in order, read by a thread of their own up to ``depth`` frames ahead: the images of the next
    frames decode (the decoders release the GIL) while this one is encoded, hashed and committed. One thread
    reads, as the caller would have; a reader's error is raised here at its frame. Close the iterator (or let it
    go) to stop the reading thread."""
    ready: queue.Queue[tuple[Any, BaseException | None]] = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()
    end = object()

    def put(item: tuple[Any, BaseException | None]) -> bool:
        while not stop.is_set():
            try:
                ready.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def read() -> None:
        try:
            for frame in frames:
                if not put((frame, None)):
                    return
        except BaseException as err:  # the consumer raises it, after the frames read before it
            put((end, err))
            return
        put((end, None))

    reader = threading.Thread(target=read, daemon=True, name="capture-read-ahead")
    reader.start()
    try:
        while True:
            frame, err = ready.get()
            if err is not None:
                raise err
            if frame is end:
                return
            yield frame
    finally:
        stop.set()
