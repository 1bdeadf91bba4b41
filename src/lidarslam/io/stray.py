"""Stray Scanner exports (iPhone/iPad LiDAR).

Layout::

    depth/NNNNNN.png        uint16 depth, millimetres, 256x192
    confidence/NNNNNN.png   uint8 0/1/2 (2 = high), optional
    camera_matrix.csv       3x3 K of the colour stream (1920x1440), scaled here to the depth resolution
    odometry.csv            timestamp, frame, x, y, z, qx, qy, qz, qw: ARKit T_world_camera, OpenCV axes
    imu.csv                 timestamp, a_x, a_y, a_z, alpha_x, alpha_y, alpha_z (m/s², rad/s), optional

Frames are stamped with odometry.csv's timestamps; its poses are the capture's reference trajectory.
A depth image without an odometry row is an error naming the frame; odometry rows without a depth image
(a capture with gaps) are skipped and counted in ``Capture.notes``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import DepthError, ReaderError
from lidarslam.geometry.se3 import matrix_from_quaternion
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io._depth_common import read_depth_png_mm, read_matrix_txt, read_numeric_csv, read_png
from lidarslam.types.depth import Capture, DepthFrame, ImuSamples, LazyFrames, scale_intrinsics

#: The IMU axes in the depth camera's (OpenCV) frame for Stray's landscape captures: x_cam = -y_imu,
#: y_cam = -x_imu, z_cam = -z_imu (the back camera faces away from the screen's normal).
STRAY_R_CAMERA_IMU = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

#: Resolution of the colour stream that camera_matrix.csv refers to.
STRAY_COLOR_SIZE = (1920, 1440)


def is_stray(path: Path) -> bool:
    """A folder with depth/ and camera_matrix.csv."""
    return path.is_dir() and (path / "depth").is_dir() and (path / "camera_matrix.csv").is_file()


def read_imu_csv(path: Path) -> ImuSamples:
    """Stray's imu.csv: (N,) stamps, accel (N, 3) m/s², gyro (N, 3) rad/s."""
    table = read_numeric_csv(path, columns=7)
    return ImuSamples(table[:, 0].copy(), table[:, 1:4].copy(), table[:, 4:7].copy(), STRAY_R_CAMERA_IMU.copy(),
                      accel_sign=-1.0)  # CoreMotion: minus the specific force


def read_stray(path: str | Path, *, color_size: tuple[int, int] = STRAY_COLOR_SIZE) -> Capture:
    """Read a Stray Scanner export folder (frames load lazily)."""
    root = Path(path)
    if not is_stray(root):
        raise ReaderError(f"{root}: not a Stray Scanner export (needs depth/ and camera_matrix.csv)")
    depth_files = {int(p.stem): p for p in (root / "depth").glob("*.png") if p.stem.isdigit()}
    if not depth_files:
        raise ReaderError(f"{root / 'depth'}: no NNNNNN.png depth images")
    K_color = read_matrix_txt(root / "camera_matrix.csv", (3, 3))
    odometry = read_numeric_csv(root / "odometry.csv", columns=9)
    rows = {round(r[1]): r for r in odometry}
    missing = sorted(set(depth_files) - set(rows))
    if missing:
        raise ReaderError(
            f"{root / 'odometry.csv'}: no row for depth frame {missing[0]} ({len(missing)} frames without a stamp)"
        )
    numbers = sorted(depth_files)
    stamps = np.array([rows[n][0] for n in numbers])
    if np.any(np.diff(stamps) <= 0):
        bad = numbers[int(np.nonzero(np.diff(stamps) <= 0)[0][0]) + 1]
        raise ReaderError(f"{root / 'odometry.csv'}: timestamp of frame {bad} does not increase")
    try:
        poses = np.stack([matrix_from_quaternion(rows[n][2:5], rows[n][5:9]) for n in numbers])
    except Exception as err:
        raise ReaderError(f"{root / 'odometry.csv'}: invalid pose: {err}") from err
    notes: list[str] = []
    gaps = sorted(set(rows) - set(depth_files))
    if gaps:
        notes.append(f"{len(gaps)} odometry rows have no depth image (first: frame {gaps[0]}); skipped")
    first = read_depth_png_mm(depth_files[numbers[0]])
    h, w = first.shape
    K = scale_intrinsics(K_color, w / color_size[0], h / color_size[1])
    conf_dir = root / "confidence"
    has_conf = conf_dir.is_dir()

    def load(i: int) -> DepthFrame:
        n = numbers[i]
        depth = read_depth_png_mm(depth_files[n])
        if depth.shape != (h, w):
            raise ReaderError(
                f"{depth_files[n]}: depth frame {n} is {depth.shape[1]}x{depth.shape[0]}, the capture is {w}x{h}"
            )
        conf: NDArray[np.uint8] | None = None
        if has_conf:
            conf = np.asarray(read_png(conf_dir / f"{n:06d}.png", what="confidence"), dtype=np.uint8)
        try:
            return DepthFrame(depth, K, float(stamps[i]), n, conf, poses[i], str(depth_files[n]))
        except DepthError as err:
            raise ReaderError(str(err)) from err

    imu = read_imu_csv(root / "imu.csv") if (root / "imu.csv").is_file() else None
    reference = Trajectory(stamps, poses)
    return Capture(root.name, LazyFrames(len(numbers), load), reference, imu, "stray", tuple(notes))


def write_stray(
    path: str | Path,
    frames: list[DepthFrame],
    *,
    color_size: tuple[int, int] = STRAY_COLOR_SIZE,
    imu: ImuSamples | None = None,
) -> None:
    """Write frames as a Stray Scanner export (depth mm PNGs, confidence, K, odometry.csv, imu.csv)."""
    from PIL import Image

    from lidarslam.errors import WriterError
    from lidarslam.geometry.se3 import quaternion_from_matrix

    root = Path(path)
    try:
        (root / "depth").mkdir(parents=True, exist_ok=True)
        (root / "confidence").mkdir(exist_ok=True)
        h, w = frames[0].shape
        K = scale_intrinsics(frames[0].K, color_size[0] / w, color_size[1] / h)
        np.savetxt(root / "camera_matrix.csv", K, delimiter=",", fmt="%.8f")
        lines = ["timestamp, frame, x, y, z, qx, qy, qz, qw"]
        for i, f in enumerate(frames):
            mm = np.where(np.isfinite(f.depth), np.clip(f.depth * 1000.0, 0, 65535), 0).round().astype(np.uint16)
            Image.fromarray(mm).save(root / "depth" / f"{i:06d}.png")
            conf = f.confidence if f.confidence is not None else np.full(f.shape, 2, np.uint8)
            Image.fromarray(conf).save(root / "confidence" / f"{i:06d}.png")
            T = f.T_world_camera if f.T_world_camera is not None else np.eye(4)
            t, q = quaternion_from_matrix(T)
            lines.append(f"{f.stamp:.9f}, {i:06d}, " + ", ".join(f"{v:.9f}" for v in (*t, *q)))
        (root / "odometry.csv").write_text("\n".join(lines) + "\n")
        if imu is not None:
            rows = ["timestamp, a_x, a_y, a_z, alpha_x, alpha_y, alpha_z"]
            for s, a, g in zip(imu.stamps, imu.accel, imu.gyro, strict=True):
                rows.append(", ".join(f"{v:.9f}" for v in (s, *a, *g)))
            (root / "imu.csv").write_text("\n".join(rows) + "\n")
    except OSError as err:
        raise WriterError(f"{root}: cannot write Stray export: {err}") from err
