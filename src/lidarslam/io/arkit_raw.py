"""Raw ARKit dumps: ``metadata.json`` + ``frames.jsonl`` with per-frame intrinsics and poses.

Layout::

    metadata.json          device, app and scan mode (read for the capture's name only)
    frames.jsonl           one JSON object a line: timestamp, depth_path, confidence_path, depth_width,
                           depth_height, intrinsics_depth (3x3, already at depth resolution),
                           camera_to_world (4x4, ARKit camera axes: x right, y up, z backward)
    depth/*.float32        raw little-endian float32 metres, depth_height x depth_width
    confidence/*.uint8     raw uint8 0/1/2

The poses are converted to OpenCV camera axes (x right, y down, z forward) so that
``T_world_camera @ frame.points()`` lands in the world, like every other reader here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import DepthError, ReaderError
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io._depth_common import path_inside
from lidarslam.types.depth import Capture, DepthFrame, LazyFrames

#: OpenCV camera axes expressed in ARKit's camera axes (flip y and z).
T_ARKIT_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def is_arkit_raw(path: Path) -> bool:
    return path.is_dir() and (path / "frames.jsonl").is_file()


def _field(record: dict[str, Any], key: str, where: str) -> Any:
    if key not in record:
        raise ReaderError(f"{where}: missing field '{key}'")
    return record[key]


def _matrix(record: dict[str, Any], key: str, shape: tuple[int, int], where: str) -> NDArray[np.float64]:
    try:
        m = np.array(_field(record, key, where), dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ReaderError(f"{where}: field '{key}' is not a numeric matrix") from err
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise ReaderError(f"{where}: field '{key}' must be a finite {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    return m


def _raw(path: Path, dtype: type, count: int, where: str) -> NDArray[Any]:
    try:
        data: NDArray[Any] = np.fromfile(path, dtype=dtype)
    except FileNotFoundError as err:
        raise ReaderError(f"{where}: {path} is missing") from err
    except OSError as err:
        raise ReaderError(f"{where}: cannot read {path}: {err}") from err
    if data.size != count:
        raise ReaderError(f"{where}: {path} holds {data.size} values, expected {count}")
    return data


def read_arkit_raw(path: str | Path) -> Capture:
    """Read a raw ARKit dump folder (frames load lazily, records are parsed up front)."""
    root = Path(path)
    jsonl = root / "frames.jsonl"
    if not jsonl.is_file():
        raise ReaderError(f"{root}: not a raw ARKit dump (frames.jsonl is missing)")
    name = _capture_name(root)
    records = _frame_records(root, jsonl)
    stamps = np.array([float(r["timestamp"]) for r in records])
    if np.any(np.diff(stamps) <= 0):
        bad = int(np.nonzero(np.diff(stamps) <= 0)[0][0]) + 1
        raise ReaderError(f"{records[bad]['_where']}: timestamp does not increase")
    poses = np.stack([r["_T"] for r in records])

    def load(i: int) -> DepthFrame:
        rec = records[i]
        where = rec["_where"]
        w, h = int(rec["depth_width"]), int(rec["depth_height"])
        depth = _raw(rec["_depth"], np.float32, w * h, where).reshape(h, w)
        conf = None
        if rec.get("confidence_path"):
            conf = _raw(rec["_confidence"], np.uint8, w * h, where).reshape(h, w)
        try:
            return DepthFrame(depth, rec["_K"], float(stamps[i]), i, conf, poses[i], where)
        except DepthError as err:
            raise ReaderError(str(err)) from err

    return Capture(name, LazyFrames(len(records), load), Trajectory(stamps, poses), None, "arkit-raw")


def _capture_name(root: Path) -> str:
    """The folder's name, with the device and scan mode of metadata.json when it gives them."""
    name = root.name
    if (root / "metadata.json").is_file():
        try:
            meta = json.loads((root / "metadata.json").read_text())
        except (OSError, ValueError) as err:  # ValueError: JSONDecodeError and UnicodeDecodeError
            raise ReaderError(f"{root / 'metadata.json'}: invalid JSON: {err}") from err
        if isinstance(meta, dict) and meta.get("scan_mode"):
            name = f"{root.name} ({meta.get('device_model', 'ARKit')}, {meta['scan_mode']})"
    return name


def _frame_records(root: Path, jsonl: Path) -> list[dict[str, Any]]:
    """The checked records of frames.jsonl, one a non-blank line; errors name the file and line."""
    records: list[dict[str, Any]] = []
    try:
        text = jsonl.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ReaderError(f"{jsonl}: cannot read: {err}") from err
    for lineno, line in enumerate(text.splitlines(), start=1):
        if line.strip():
            records.append(_frame_record(root, line, f"{jsonl}:{lineno}", len(records)))
    if not records:
        raise ReaderError(f"{jsonl}: no frame records")
    return records


def _frame_record(root: Path, line: str, where: str, index: int) -> dict[str, Any]:
    """One line's record, with the resolved files (``_depth``, ``_confidence``), ``_K``, ``_T`` (OpenCV axes)."""
    try:
        rec = json.loads(line)
    except json.JSONDecodeError as err:
        raise ReaderError(f"{where}: invalid JSON: {err.msg}") from err
    if not isinstance(rec, dict):
        raise ReaderError(f"{where}: a frame record must be a JSON object")
    rec["_where"] = where
    for key in ("timestamp", "depth_path", "depth_width", "depth_height"):
        _field(rec, key, where)
    if not isinstance(rec["depth_path"], str) or not isinstance(rec.get("confidence_path") or "", str):
        raise ReaderError(f"{where}: 'depth_path' and 'confidence_path' must be strings")
    # A capture is a folder of its own: a record must not make the reader open files elsewhere.
    rec["_depth"] = path_inside(root, rec["depth_path"], "depth_path", where, index)
    if rec.get("confidence_path"):
        rec["_confidence"] = path_inside(root, rec["confidence_path"], "confidence_path", where, index)
    try:
        rec["timestamp"], rec["depth_width"], rec["depth_height"] = (
            float(rec["timestamp"]), int(rec["depth_width"]), int(rec["depth_height"])
        )
    except (TypeError, ValueError, OverflowError) as err:
        raise ReaderError(f"{where}: timestamp, depth_width and depth_height must be numbers ({err})") from err
    rec["_K"] = _matrix(rec, "intrinsics_depth", (3, 3), where)
    rec["_T"] = _matrix(rec, "camera_to_world", (4, 4), where) @ T_ARKIT_OPENCV
    rec["_T"][3] = (0.0, 0.0, 0.0, 1.0)
    return rec
