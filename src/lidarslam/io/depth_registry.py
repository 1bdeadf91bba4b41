"""Pick the depth capture reader from a folder's content (rosbags-style explicit registry).

``read_capture(path) -> Capture`` with frames (lazy), the device's reference trajectory, IMU samples (or
None) and a name. The reference poses are never fed to the mapper unless the caller asks.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from lidarslam.errors import ReaderError
from lidarslam.io.arkit_raw import is_arkit_raw, read_arkit_raw
from lidarslam.io.rosbag_depth import is_depth_rosbag, read_depth_rosbag
from lidarslam.io.scanner3d import is_scanner3d, read_scanner3d
from lidarslam.io.sevenscenes import is_sevenscenes, read_sevenscenes
from lidarslam.io.stray import is_stray, read_stray
from lidarslam.io.tum_rgbd import is_tum_rgbd, read_tum_rgbd
from lidarslam.types.depth import Capture

#: (format name, detector, reader), tried in order.
DEPTH_READERS: tuple[tuple[str, Callable[[Path], bool], Callable[[Path], Capture]], ...] = (
    ("stray", is_stray, read_stray),
    ("arkit-raw", is_arkit_raw, read_arkit_raw),
    ("3dscanner", is_scanner3d, read_scanner3d),
    ("7scenes", is_sevenscenes, read_sevenscenes),
    ("tum-rgbd", is_tum_rgbd, read_tum_rgbd),
    ("rosbag", is_depth_rosbag, read_depth_rosbag),
)


def detect_format(path: str | Path) -> str:
    """The format name of a capture folder, or ReaderError saying what was looked for."""
    p = Path(path)
    if not p.exists():
        raise ReaderError(f"{p}: capture does not exist")
    if not p.is_dir() and not is_depth_rosbag(p):
        raise ReaderError(f"{p}: a depth capture is a folder (Stray, ARKit, 3D Scanner App, 7-Scenes, TUM RGB-D)"
                          " or a depth ROS bag")
    for name, detect, _ in DEPTH_READERS:
        if detect(p):
            return name
    raise ReaderError(
        f"{p}: unknown capture layout: expected depth/ + camera_matrix.csv (Stray), frames.jsonl (ARKit raw)"
        ", frame_NNNNN.json + depth_NNNNN.png (3D Scanner App), frame-NNNNNN.depth.png (7-Scenes), depth.txt"
        " (TUM RGB-D) or a ROS2 bag with a sensor_msgs/Image topic"
    )


def read_capture(path: str | Path, *, format: str | None = None) -> Capture:
    """Read a depth capture folder with the reader its content calls for (or the named ``format``)."""
    name = format or detect_format(path)
    for fmt, _, reader in DEPTH_READERS:
        if fmt == name:
            return reader(Path(path))
    raise ReaderError(f"unknown depth capture format '{name}' (known: {', '.join(f for f, _, _ in DEPTH_READERS)})")
