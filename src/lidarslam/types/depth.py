"""One depth frame of a range camera (iPhone LiDAR, Kinect) and a capture of many.

A :class:`DepthFrame` holds the depth image in metres, an optional per-pixel confidence, the pinhole
intrinsics ``K`` already scaled to the depth resolution, the stamp, and (optionally) the device's own
pose ``T_world_camera``. The camera frame is OpenCV's: x right, y down, z forward.

This module is light on purpose (numpy only): the readers in :mod:`lidarslam.io` import it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, overload

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import DepthError


@dataclass(frozen=True, eq=False)
class DepthFrame:
    """A depth image with its intrinsics.

    depth: (H, W) float32, metres; 0, negative, NaN or inf mark a pixel without a return.
    K: (3, 3) float64 pinhole intrinsics at the depth resolution (fx, fy, cx, cy in pixels).
    stamp: seconds.
    index: the frame's number in its capture (used in error messages).
    confidence: (H, W) uint8 or None; ARKit's 0 low, 1 medium, 2 high.
    T_world_camera: (4, 4) device pose (ARKit, ground truth) or None. The mapper never reads it.
    """

    depth: NDArray[np.float32]
    K: NDArray[np.float64]
    stamp: float
    index: int = 0
    confidence: NDArray[np.uint8] | None = None
    T_world_camera: NDArray[np.float64] | None = None
    source: str = ""

    def __post_init__(self) -> None:
        where = f"depth frame {self.index}" + (f" ({self.source})" if self.source else "")
        depth = np.asarray(self.depth)
        if depth.ndim != 2 or depth.shape[0] < 2 or depth.shape[1] < 2:
            raise DepthError(f"{where}: depth must be a 2D image, got shape {depth.shape}")
        if not np.issubdtype(depth.dtype, np.floating):
            raise DepthError(f"{where}: depth must be float metres, got dtype {depth.dtype}")
        object.__setattr__(self, "depth", np.ascontiguousarray(depth, dtype=np.float32))
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise DepthError(f"{where}: intrinsics K must be a finite 3x3 matrix, got {K.tolist()}")
        h, w = depth.shape
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        if fx <= 0 or fy <= 0 or not (0 <= cx <= w) or not (0 <= cy <= h):
            raise DepthError(
                f"{where}: intrinsics do not fit the {w}x{h} image"
                f" (fx={fx:.3f}, fy={fy:.3f}, cx={cx:.3f}, cy={cy:.3f});"
                " were they scaled to the depth resolution?"
            )
        object.__setattr__(self, "K", K)
        if not np.isfinite(self.stamp):
            raise DepthError(f"{where}: stamp {self.stamp} is not finite")
        object.__setattr__(self, "stamp", float(self.stamp))
        if self.confidence is not None:
            conf = np.asarray(self.confidence)
            if conf.shape != depth.shape:
                raise DepthError(f"{where}: confidence shape {conf.shape} differs from depth shape {depth.shape}")
            object.__setattr__(self, "confidence", np.ascontiguousarray(conf, dtype=np.uint8))
        if self.T_world_camera is not None:
            T = np.asarray(self.T_world_camera, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise DepthError(f"{where}: T_world_camera must be a finite 4x4 matrix")
            object.__setattr__(self, "T_world_camera", T)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the depth image."""
        h, w = self.depth.shape
        return int(h), int(w)

    def valid_mask(
        self, *, min_confidence: int = 0, min_depth_m: float = 0.05, max_depth_m: float = 10.0, stride: int = 1
    ) -> NDArray[np.bool_]:
        """Pixels (H // stride, W // stride grid) with a finite depth in range and enough confidence."""
        if stride < 1:
            raise DepthError(f"depth frame {self.index}: stride must be >= 1, got {stride}")
        d = self.depth[::stride, ::stride]
        with np.errstate(invalid="ignore"):
            mask = np.isfinite(d) & (d >= min_depth_m) & (d <= max_depth_m)
        if self.confidence is not None and min_confidence > 0:
            mask &= self.confidence[::stride, ::stride] >= min_confidence
        return mask

    def points(
        self, *, min_confidence: int = 0, min_depth_m: float = 0.05, max_depth_m: float = 10.0, stride: int = 1,
        rays: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        """Back-project the valid pixels: (N, 3) float64 in the camera frame, metres, in row-major pixel order.

        ``stride`` keeps every stride-th row and column (a cheap subsampling for 640x480 frames). ``rays``:
        the (H // stride, W // stride, 3) grid of :func:`ray_directions` for this K, shape and stride, precomputed
        by a caller that back-projects many frames of one camera (the same points, fewer operations).
        """
        mask = self.valid_mask(
            min_confidence=min_confidence, min_depth_m=min_depth_m, max_depth_m=max_depth_m, stride=stride
        )
        if rays is not None:
            if rays.shape != (*mask.shape, 3):
                raise DepthError(f"depth frame {self.index}: rays of shape {rays.shape} for a {mask.shape} grid")
            return np.asarray(rays[mask] * self.depth[::stride, ::stride][mask, None].astype(np.float64))
        rows, cols = np.nonzero(mask)
        z = self.depth[::stride, ::stride][rows, cols].astype(np.float64)
        u = cols.astype(np.float64) * stride
        v = rows.astype(np.float64) * stride
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        out = np.empty((z.shape[0], 3), dtype=np.float64)
        out[:, 0] = (u - cx) * z / fx
        out[:, 1] = (v - cy) * z / fy
        out[:, 2] = z
        return out


def ray_directions(K: NDArray[np.float64], shape: tuple[int, int], stride: int = 1) -> NDArray[np.float64]:
    """(H // stride, W // stride, 3) float64: the camera-frame point at depth 1 m of each strided pixel,
    ((u - cx) / fx, (v - cy) / fy, 1), so that a pixel's point is ``depth * ray``."""
    h, w = shape
    u = np.arange(0, w, stride, dtype=np.float64)
    v = np.arange(0, h, stride, dtype=np.float64)
    out = np.empty((len(v), len(u), 3), dtype=np.float64)
    out[..., 0] = ((u - K[0, 2]) / K[0, 0])[None, :]
    out[..., 1] = ((v - K[1, 2]) / K[1, 1])[:, None]
    out[..., 2] = 1.0
    return out


def scale_intrinsics(K: NDArray[np.float64], sx: float, sy: float) -> NDArray[np.float64]:
    """Intrinsics of an image resized by (sx, sy) (pixel-centre convention of ARKit/Stray: plain scaling)."""
    out = np.array(K, dtype=np.float64)
    out[0, :] *= sx
    out[1, :] *= sy
    out[2, :] = (0.0, 0.0, 1.0)
    return out


@dataclass(frozen=True, eq=False)
class ImuSamples:
    """Inertial samples: stamps (N,) s, accel (N, 3) m/s², gyro (N, 3) rad/s, in the device's IMU frame.

    R_camera_imu: (3, 3) rotation taking IMU-frame vectors into the depth camera's (OpenCV) frame.
    accel_sign: the accelerometer's sign convention when the source declares it (a reader knows its device):
    -1 for CoreMotion (iPhone captures: minus the specific force, gravity reads down), +1 for REP 145 (ROS,
    Android: the specific force, +9.81 m/s² up at rest); it overrides the mapper's ``motion.accel_sign``, which
    applies to samples that declare none (None).
    """

    stamps: NDArray[np.float64]
    accel: NDArray[np.float64]
    gyro: NDArray[np.float64]
    R_camera_imu: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    accel_sign: float | None = None

    def rotation_between(self, t0: float, t1: float) -> NDArray[np.float64] | None:
        """R_cam0_cam1: the camera's rotation from t0 to t1 integrated from the gyro, or None without samples."""
        from scipy.spatial.transform import Rotation

        if t1 <= t0 or len(self.stamps) < 2 or t0 < self.stamps[0] or t1 > self.stamps[-1]:
            return None
        inside = (self.stamps > t0) & (self.stamps < t1)
        times = np.concatenate([[t0], self.stamps[inside], [t1]])
        rates = np.stack([np.interp(times, self.stamps, self.gyro[:, k]) for k in range(3)], axis=1)
        mid = 0.5 * (rates[1:] + rates[:-1]) * np.diff(times)[:, None]
        R = np.eye(3)
        for step in mid:
            R = R @ Rotation.from_rotvec(step).as_matrix()
        return np.asarray(self.R_camera_imu @ R @ self.R_camera_imu.T, dtype=np.float64)

    def interval(self, t0: float, t1: float) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                    NDArray[np.float64]] | None:
        """The samples inside (t0, t1) with both ends interpolated: times (M,) s, gyro (M, 3) rad/s,
        accel (M, 3) m/s², IMU frame; None when the samples do not cover [t0, t1]."""
        if t1 <= t0 or len(self.stamps) < 2 or t0 < self.stamps[0] or t1 > self.stamps[-1]:
            return None
        inside = (self.stamps > t0) & (self.stamps < t1)
        times = np.concatenate([[t0], self.stamps[inside], [t1]])
        gyro = np.stack([np.interp(times, self.stamps, self.gyro[:, k]) for k in range(3)], axis=1)
        accel = np.stack([np.interp(times, self.stamps, self.accel[:, k]) for k in range(3)], axis=1)
        return times, gyro, accel

    def __post_init__(self) -> None:
        n = len(self.stamps)
        if self.accel.shape != (n, 3) or self.gyro.shape != (n, 3):
            raise DepthError(f"imu: {n} stamps but accel {self.accel.shape} and gyro {self.gyro.shape}")
        if self.accel_sign not in (None, -1.0, 1.0):
            raise DepthError(f"imu: accel_sign must be -1, 1 or None, got {self.accel_sign!r}")

    def appended(self, more: ImuSamples) -> ImuSamples:
        """These samples followed by those of ``more`` after the last one held (a re-sent overlap is dropped);
        ``more`` must use the same R_camera_imu. The arrays are new: the result shares nothing with either."""
        if not np.array_equal(np.asarray(more.R_camera_imu), np.asarray(self.R_camera_imu)):
            raise DepthError("imu: appended samples have another R_camera_imu than the ones held")
        if more.accel_sign != self.accel_sign:
            raise DepthError(f"imu: appended samples declare accel_sign {more.accel_sign}, the ones held"
                             f" {self.accel_sign}")
        new = more.stamps > self.stamps[-1] if len(self.stamps) else np.ones(len(more.stamps), dtype=bool)
        if np.any(np.diff(more.stamps[new]) <= 0):
            raise DepthError("imu: appended sample stamps do not increase")
        return ImuSamples(np.concatenate([self.stamps, more.stamps[new]]).astype(np.float64),
                          np.concatenate([self.accel, more.accel[new]]).astype(np.float64),
                          np.concatenate([self.gyro, more.gyro[new]]).astype(np.float64),
                          np.array(self.R_camera_imu, dtype=np.float64), self.accel_sign)

    def chunk(self, after: float, until: float) -> ImuSamples:
        """The samples with ``after < stamp <= until`` (what a streaming client sends with one frame)."""
        keep = (self.stamps > after) & (self.stamps <= until)
        return ImuSamples(self.stamps[keep], self.accel[keep], self.gyro[keep], self.R_camera_imu, self.accel_sign)

    def since(self, t: float) -> ImuSamples:
        """The samples from the last one at or before ``t`` on (all when none is): what :meth:`rotation_between`
        and :meth:`interval` need for any t0 >= t, with the same results to the bit (np.interp reads only the
        two samples around a time)."""
        first = max(0, int(np.searchsorted(self.stamps, t, side="right")) - 1)
        if first == 0:
            return self
        return ImuSamples(self.stamps[first:].copy(), self.accel[first:].copy(), self.gyro[first:].copy(),
                          self.R_camera_imu, self.accel_sign)


class LazyFrames(Sequence[DepthFrame]):
    """A sequence of frames read from disk on access (a 942-frame capture need not sit in memory)."""

    def __init__(self, count: int, load: Callable[[int], DepthFrame]) -> None:
        self._count = count
        self._load = load

    def __len__(self) -> int:
        return self._count

    @overload
    def __getitem__(self, i: int) -> DepthFrame: ...
    @overload
    def __getitem__(self, i: slice) -> list[DepthFrame]: ...
    def __getitem__(self, i: int | slice) -> DepthFrame | list[DepthFrame]:
        if isinstance(i, slice):
            return [self._load(j) for j in range(*i.indices(self._count))]
        if i < 0:
            i += self._count
        if not 0 <= i < self._count:
            raise IndexError(f"frame {i} out of range (capture has {self._count})")
        return self._load(i)

    def __iter__(self) -> Iterator[DepthFrame]:
        for i in range(self._count):
            yield self._load(i)


@dataclass(frozen=True, eq=False)
class Capture:
    """A recording: its frames, the device's own poses as a reference, inertial data, notes on skipped input.

    reference: a ``lidarslam.geometry.trajectory.Trajectory`` (T_world_camera at the frames' stamps) or None.
    The frames' ``T_world_camera`` hold the same poses; the mapper never reads either unless asked.
    """

    name: str
    frames: Sequence[DepthFrame]
    reference: Any | None = None
    imu: ImuSamples | None = None
    format: str = ""
    notes: tuple[str, ...] = field(default_factory=tuple)

    def subsampled(self, rate_hz: float | None) -> Capture:
        """Every k-th frame so that the rate is about ``rate_hz`` (None or above the capture's rate: all)."""
        if rate_hz is None or len(self.frames) < 2:
            return self
        first, last = self.frames[0].stamp, self.frames[len(self.frames) - 1].stamp
        own_rate = (len(self.frames) - 1) / max(last - first, 1e-9)
        step = max(1, round(own_rate / rate_hz))
        if step == 1:
            return self
        picked = list(range(0, len(self.frames), step))
        frames = self.frames
        sub = LazyFrames(len(picked), lambda i: frames[picked[i]])
        reference = self.reference
        if reference is not None and len(reference) == len(self.frames):  # one pose a frame: pick them alike
            reference = type(reference)(reference.stamps[picked], reference.poses[picked])
        # else (frames outside a ground truth's span have none): kept whole, the evaluation pairs poses by stamp
        return Capture(self.name, sub, reference, self.imu, self.format, self.notes)
