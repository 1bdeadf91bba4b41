"""One entry point for depth captures: pick the reader from the folder's (or bag's) content.

``read_capture(path) -> Capture`` with frames (lazy), the device's reference trajectory, IMU samples (or
None) and a name. The reference poses are never fed to the mapper unless the caller asks. The readers are
the table :data:`lidarslam.io.readers.CAPTURE_READERS`, tried in order.
"""

from __future__ import annotations

from pathlib import Path

from lidarslam.errors import ReaderError
from lidarslam.io.readers import CAPTURE_READERS, choose
from lidarslam.io.rosbag.depth import is_depth_rosbag
from lidarslam.types.depth import Capture


def detect_format(path: str | Path) -> str:
    """The format name of a capture folder, or ReaderError saying what was looked for."""
    p = Path(path)
    if not p.exists():
        raise ReaderError(f"{p}: capture does not exist")
    if not p.is_dir() and not is_depth_rosbag(p):
        raise ReaderError(f"{p}: a depth capture is a folder (Stray, ARKit, 3D Scanner App, 7-Scenes, TUM RGB-D)"
                          " or a depth ROS bag")
    name, _ = choose(CAPTURE_READERS, p, b"")
    if name is not None:
        return name
    raise ReaderError(
        f"{p}: unknown capture layout: expected depth/ + camera_matrix.csv (Stray), frames.jsonl (ARKit raw)"
        ", frame_NNNNN.json + depth_NNNNN.png (3D Scanner App), frame-NNNNNN.depth.png (7-Scenes), depth.txt"
        " (TUM RGB-D) or a ROS2 bag with a sensor_msgs/Image topic"
    )


def read_capture(path: str | Path, *, format: str | None = None) -> Capture:
    """Read a depth capture folder with the reader its content calls for (or the named ``format``)."""
    name = format or detect_format(path)
    if name in CAPTURE_READERS:
        return CAPTURE_READERS[name].read(Path(path))
    raise ReaderError(f"unknown depth capture format '{name}' (known: {', '.join(CAPTURE_READERS)})")
