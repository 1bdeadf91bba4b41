"""7-Scenes / TUM-RGB-D-style folders of Kinect depth frames with ground-truth poses.

Layout (7-Scenes)::

    frame-NNNNNN.depth.png   uint16 millimetres, 640x480; 0 and 65535 mark no return
    frame-NNNNNN.pose.txt    4x4 T_world_camera (OpenCV axes)
    camera-intrinsics.txt    3x3 K (optional; 7-Scenes' Kinect: fx = fy = 585, cx = 320, cy = 240)

7-Scenes frames carry no time: frame N is stamped N / 30 s, the Kinect's rate.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lidarslam.errors import DepthError, ReaderError
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io._depth_common import read_depth_png_mm, read_matrix_txt
from lidarslam.types.depth import Capture, DepthFrame, LazyFrames

KINECT_RATE_HZ = 30.0
SEVENSCENES_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
_DEPTH_NAME = re.compile(r"^frame-(\d+)\.depth\.png$")


def is_sevenscenes(path: Path) -> bool:
    return path.is_dir() and any(_DEPTH_NAME.match(p.name) for p in path.glob("frame-*.depth.png"))


def read_sevenscenes(path: str | Path, *, rate_hz: float = KINECT_RATE_HZ) -> Capture:
    """Read a 7-Scenes sequence folder; every depth frame needs its pose file."""
    root = Path(path)
    frames = sorted((int(m.group(1)), p) for p in root.glob("frame-*.depth.png") if (m := _DEPTH_NAME.match(p.name)))
    if not frames:
        raise ReaderError(f"{root}: no frame-NNNNNN.depth.png images")
    K = (
        read_matrix_txt(root / "camera-intrinsics.txt", (3, 3))
        if (root / "camera-intrinsics.txt").is_file()
        else SEVENSCENES_K
    )
    poses = []
    for n, _ in frames:
        pose_path = root / f"frame-{n:06d}.pose.txt"
        if not pose_path.is_file():
            raise ReaderError(f"{pose_path}: pose file of depth frame {n} is missing")
        T = read_matrix_txt(pose_path, (4, 4))
        if not np.allclose(T[3], (0, 0, 0, 1), atol=1e-6):
            raise ReaderError(f"{pose_path}: last row of the pose must be 0 0 0 1")
        poses.append(T)
    numbers = [n for n, _ in frames]
    notes: tuple[str, ...] = ()
    gaps = numbers[-1] - numbers[0] + 1 - len(numbers)
    if gaps:
        notes = (f"{gaps} frame numbers missing between {numbers[0]} and {numbers[-1]}",)
    stamps = np.array(numbers, dtype=np.float64) / rate_hz
    pose_arr = np.stack(poses)

    def load(i: int) -> DepthFrame:
        n, p = frames[i]
        depth = read_depth_png_mm(p, invalid=(0, 65535))
        try:
            return DepthFrame(depth, K, float(stamps[i]), n, None, pose_arr[i], str(p))
        except DepthError as err:
            raise ReaderError(str(err)) from err

    return Capture(root.name, LazyFrames(len(frames), load), Trajectory(stamps, pose_arr), None, "7scenes", notes)
