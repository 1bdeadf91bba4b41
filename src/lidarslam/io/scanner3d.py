"""3D Scanner App (Laan Labs) "All Data" exports of iPhone/iPad LiDAR scans.

Layout (one folder, five-digit frame numbers)::

    frame_NNNNN.json   per frame: cameraPoseARFrame (16 floats, row-major camera-to-world, ARKit/OpenGL camera
                       axes: x right, y up, looking down -z), intrinsics (9 floats, row-major 3x3 K of the
                       1920x1440 colour image), time (s, the device's uptime clock), GPS, exposure, ...
    depth_NNNNN.png    uint16 depth, millimetres, 256x192 (0 = no return)
    conf_NNNNN.png     uint8 ARKit confidence 0/1/2 (2 = high), optional
    frame_NNNNN.jpg    colour, only some frames (not read); info.json: scan metadata (its title names the capture)

The poses are turned into OpenCV camera axes (x right, y down, z forward), like every reader here, and K is
scaled to the depth resolution per frame (the app records each frame's intrinsics; they vary by a few pixels
with focus). The capture has no inertial samples; ARKit's poses are its reference.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import DepthError, ReaderError, WriterError
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io._depth_common import read_depth_png_mm, read_png
from lidarslam.types.depth import Capture, DepthFrame, LazyFrames, scale_intrinsics

#: OpenCV camera axes expressed in ARKit's (OpenGL) camera axes: flip y and z.
T_GL_CV = np.diag([1.0, -1.0, -1.0, 1.0])

#: Resolution of the colour image the recorded intrinsics refer to.
SCANNER3D_COLOR_SIZE = (1920, 1440)

_RECORD_NAME = re.compile(r"^frame_(\d+)\.json$")


def is_scanner3d(path: Path) -> bool:
    """A folder with frame_NNNNN.json records and depth_NNNNN.png images."""
    if not path.is_dir():
        return False
    first = next((p for p in path.glob("frame_*.json") if _RECORD_NAME.match(p.name)), None)
    return first is not None and (path / f"depth_{_RECORD_NAME.match(first.name).group(1)}.png").is_file()  # type: ignore[union-attr]


def _numbers(record: dict[str, Any], key: str, count: int, where: Path) -> NDArray[np.float64]:
    if key not in record:
        raise ReaderError(f"{where}: missing field '{key}'")
    try:
        values = np.array(record[key], dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ReaderError(f"{where}: field '{key}' is not a list of numbers") from err
    if values.shape != (count,) or not np.all(np.isfinite(values)):
        raise ReaderError(f"{where}: field '{key}' must hold {count} finite numbers, got shape {values.shape}")
    return values


def read_record(path: Path, color_size: tuple[int, int], depth_size: tuple[int, int]) -> tuple[
        float, NDArray[np.float64], NDArray[np.float64]]:
    """(time s, K (3, 3) at the depth resolution ``depth_size`` (W, H), T_world_camera (4, 4) in OpenCV axes) of
    one frame_NNNNN.json."""
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as err:  # ValueError: JSONDecodeError and UnicodeDecodeError
        raise ReaderError(f"{path}: invalid JSON: {err}") from err
    if not isinstance(record, dict):
        raise ReaderError(f"{path}: a frame record must be a JSON object")
    stamp = _numbers({"time": [record.get("time")]} if "time" in record else {}, "time", 1, path)[0]
    K_color = _numbers(record, "intrinsics", 9, path).reshape(3, 3)
    T_gl = _numbers(record, "cameraPoseARFrame", 16, path).reshape(4, 4)
    if not np.allclose(T_gl[3], (0.0, 0.0, 0.0, 1.0), atol=1e-5):
        raise ReaderError(f"{path}: cameraPoseARFrame's last row must be 0 0 0 1 (a row-major camera-to-world)")
    T = T_gl @ T_GL_CV
    T[3] = (0.0, 0.0, 0.0, 1.0)
    K = scale_intrinsics(K_color, depth_size[0] / color_size[0], depth_size[1] / color_size[1])
    return float(stamp), K, T


def read_scanner3d(path: str | Path, *, color_size: tuple[int, int] = SCANNER3D_COLOR_SIZE) -> Capture:
    """Read a 3D Scanner App "All Data" folder (records parsed up front, images loaded lazily)."""
    root = Path(path)
    records = sorted((int(m.group(1)), p) for p in root.glob("frame_*.json") if (m := _RECORD_NAME.match(p.name)))
    if not records:
        raise ReaderError(f"{root}: not a 3D Scanner App export (no frame_NNNNN.json records)")
    width = len(_RECORD_NAME.match(records[0][1].name).group(1))  # type: ignore[union-attr]
    depth_paths = {n: root / f"depth_{n:0{width}d}.png" for n, _ in records}
    missing = [n for n in depth_paths if not depth_paths[n].is_file()]
    if missing:
        raise ReaderError(f"{depth_paths[missing[0]]}: depth image of frame {missing[0]} is missing"
                          f" ({len(missing)} frames without one)")
    first = read_depth_png_mm(depth_paths[records[0][0]])
    h, w = first.shape
    parsed = [read_record(p, color_size, (w, h)) for _, p in records]
    stamps = np.array([s for s, _, _ in parsed])
    if np.any(np.diff(stamps) <= 0):
        bad = int(np.nonzero(np.diff(stamps) <= 0)[0][0]) + 1
        raise ReaderError(f"{records[bad][1]}: time {stamps[bad]} does not follow the previous frame's")
    poses = np.stack([T for _, _, T in parsed])
    numbers = [n for n, _ in records]

    def load(i: int) -> DepthFrame:
        n = numbers[i]
        depth = read_depth_png_mm(depth_paths[n])
        if depth.shape != (h, w):
            raise ReaderError(f"{depth_paths[n]}: depth frame {n} is {depth.shape[1]}x{depth.shape[0]}, the capture"
                              f" is {w}x{h}")
        conf_path = root / f"conf_{n:0{width}d}.png"
        conf = np.asarray(read_png(conf_path, what="confidence"), dtype=np.uint8) if conf_path.is_file() else None
        try:
            return DepthFrame(depth, parsed[i][1], float(stamps[i]), n, conf, poses[i], str(depth_paths[n]))
        except DepthError as err:
            raise ReaderError(str(err)) from err

    return Capture(_title(root), LazyFrames(len(records), load), Trajectory(stamps, poses), None, "3dscanner")


def _title(root: Path) -> str:
    """The folder's name, with info.json's scan title when there is one."""
    try:
        info = json.loads((root / "info.json").read_text())
    except (OSError, ValueError):
        return root.name
    title = info.get("title") if isinstance(info, dict) else None
    return f"{root.name} ({title})" if isinstance(title, str) and title else root.name


def write_scanner3d(path: str | Path, frames: list[DepthFrame], *,
                    color_size: tuple[int, int] = SCANNER3D_COLOR_SIZE) -> None:
    """Write frames as a 3D Scanner App export (depth mm PNGs, confidence, one JSON record a frame)."""
    from PIL import Image

    root = Path(path)
    try:
        root.mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(frames):
            mm = np.where(np.isfinite(f.depth), np.clip(f.depth * 1000.0, 0, 65535), 0).round().astype(np.uint16)
            Image.fromarray(mm).save(root / f"depth_{i:05d}.png")
            conf = f.confidence if f.confidence is not None else np.full(f.shape, 2, np.uint8)
            Image.fromarray(conf).save(root / f"conf_{i:05d}.png")
            h, w = f.shape
            K = scale_intrinsics(f.K, color_size[0] / w, color_size[1] / h)
            T = (f.T_world_camera if f.T_world_camera is not None else np.eye(4)) @ T_GL_CV
            record = {"time": f.stamp, "frame_index": i, "intrinsics": K.ravel().tolist(),
                      "cameraPoseARFrame": T.ravel().tolist()}
            (root / f"frame_{i:05d}.json").write_text(json.dumps(record, indent=2))
    except OSError as err:
        raise WriterError(f"{root}: cannot write 3D Scanner App export: {err}") from err
