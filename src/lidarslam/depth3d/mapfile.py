"""A 3D map that loads back: ``mapper.saved_map().save(dir)``, then ``load_map3d(dir)``.

Everything :meth:`lidarslam.depth3d.mapper.Mapper3D.continuing` needs to go on mapping: the config, every
keyframe as the mapper keeps it (frame index, stamp, session, optimised pose ``T_world_camera``, its tracking
points and map points in its own camera frame, downsampled as the mapper holds them, its strided depth and
intrinsics for the TSDF, its close-up voxel scale) and the pose graph's edges. The mapper keeps no normals.

The file is ``DIR/map3d.npz``, a plain numpy archive read with ``allow_pickle=False``:

- ``header``: a 0-d unicode array, JSON ``{"format": "lidarslam.map3d", "version": 1, "config": {...}}``
  (``config`` as :func:`lidarslam.depth3d.config.config_to_dict` gives it);
- per keyframe (K of them): ``kf_frame_index`` (K,) int64 (the frame's index in its capture),
  ``kf_session`` (K,) int64 (0: the first capture, 1: the first continuation, ...), ``kf_stamp`` (K,) float64
  seconds (its capture's clock), ``kf_pose`` (K, 4, 4) T_world_camera, ``kf_scale`` (K,) float64,
  ``kf_K`` (K, 3, 3) intrinsics of the strided depth, ``kf_depth_shape`` (K, 2) int64 rows, columns;
- ragged per-keyframe arrays, concatenated in keyframe order with (K + 1,) int64 offsets (keyframe k owns rows
  ``offsets[k]:offsets[k + 1]``): ``kf_points`` (P, 3) with ``kf_points_offsets``, ``kf_map_points`` (M, 3) with
  ``kf_map_points_offsets`` (metres, camera frame); ``kf_depth`` (D,) float32 metres (0: invalid), each
  keyframe's depth row-major, its length the product of its ``kf_depth_shape``;
- per edge (E of them): ``edge_ij`` (E, 2) int64 keyframe indices, ``edge_T_i_j`` (E, 4, 4) (node j in node i's
  frame), ``edge_sigmas`` (E, 6) rotation rad then translation m (the edge's information is diag(1 / sigma²):
  the mapper's edges are diagonal, so the sigmas keep them exactly), ``edge_kind`` (E,) "odometry" or "loop"
  (loop edges are robust: Huber).

A version this code does not read, a foreign or damaged file, or a field of the wrong shape is one
:class:`DepthError` line naming the file and what is wrong.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d.config import MapperConfig, config_from_dict
from lidarslam.depth3d.keyframe import Keyframe
from lidarslam.depth3d.pose_graph import Edge
from lidarslam.errors import DepthError, LidarSlamError, WriterError
from lidarslam.geometry.se3 import transform_points_3d
from lidarslam.io.map_archive import (
    checked_field,
    checked_offsets,
    concatenate_ragged,
    read_archive,
    read_header,
)

FloatArray = NDArray[np.float64]

MAP3D_FORMAT_VERSION = 1
MAP3D_FILE = "map3d.npz"
MAP3D_FORMAT = "lidarslam.map3d"
EDGE_KINDS = ("odometry", "loop")


@dataclass(frozen=True)
class SavedMap3D:
    """A 3D map as saved by :meth:`save` and read by :func:`load_map3d` (see the module docstring).

    keyframes: the mapper's own records (:class:`Keyframe`), poses optimised; edges: its pose graph.
    """

    config: dict[str, Any]
    keyframes: tuple[Keyframe, ...]
    edges: tuple[Edge, ...]
    version: int = MAP3D_FORMAT_VERSION

    @property
    def sessions(self) -> int:
        """How many captures made the map."""
        return 1 + max(kf.session for kf in self.keyframes)

    def mapper_config(self) -> MapperConfig:
        """The config the map was made with."""
        return config_from_dict(self.config)

    def keyframe_poses(self) -> FloatArray:
        """(K, 4, 4) the optimised T_world_camera of the keyframes, in keyframe order."""
        return np.stack([kf.T_world_camera for kf in self.keyframes])

    def world_map_points(self) -> FloatArray:
        """(N, 3) float64 metres: every keyframe's map points in the world frame at its pose (not merged)."""
        return np.vstack([transform_points_3d(kf.T_world_camera, kf.map_points) for kf in self.keyframes])

    def save(self, directory: str | Path) -> Path:
        """Write ``directory/map3d.npz`` (the folder is created); returns the file's path."""
        path = Path(directory) / MAP3D_FILE
        header = {"format": MAP3D_FORMAT, "version": self.version, "config": self.config}
        kfs, edges = self.keyframes, self.edges
        points, points_offsets = _concatenate([kf.points for kf in kfs])
        map_points, map_offsets = _concatenate([kf.map_points for kf in kfs])
        arrays: dict[str, Any] = {  # Any: savez's keyword arguments include allow_pickle
            "header": np.array(json.dumps(header)),
            "kf_frame_index": np.array([kf.frame_index for kf in kfs], dtype=np.int64),
            "kf_session": np.array([kf.session for kf in kfs], dtype=np.int64),
            "kf_stamp": np.array([kf.stamp for kf in kfs], dtype=np.float64),
            "kf_pose": np.array([kf.T_world_camera for kf in kfs], dtype=np.float64).reshape(-1, 4, 4),
            "kf_scale": np.array([kf.scale for kf in kfs], dtype=np.float64),
            "kf_K": np.array([kf.K for kf in kfs], dtype=np.float64).reshape(-1, 3, 3),
            "kf_depth_shape": np.array([kf.depth.shape for kf in kfs], dtype=np.int64).reshape(-1, 2),
            "kf_depth": np.concatenate([np.asarray(kf.depth, dtype=np.float32).ravel() for kf in kfs]),
            "kf_points": points,
            "kf_points_offsets": points_offsets,
            "kf_map_points": map_points,
            "kf_map_points_offsets": map_offsets,
            "edge_ij": np.array([(e.i, e.j) for e in edges], dtype=np.int64).reshape(-1, 2),
            "edge_T_i_j": np.array([e.T_i_j for e in edges], dtype=np.float64).reshape(-1, 4, 4),
            "edge_sigmas": np.array([e.sigmas for e in edges], dtype=np.float64).reshape(-1, 6),
            "edge_kind": np.array([EDGE_KINDS[int(e.loop)] for e in edges], dtype=np.str_).reshape(-1),
        }
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with path.open("wb") as f:
                np.savez(f, **arrays)  # no object arrays: nothing is pickled
        except OSError as err:
            raise WriterError(f"{path}: cannot write the map: {err.strerror}") from err
        return path


def load_map3d(directory: str | Path) -> SavedMap3D:
    """Read the map a run folder holds (``directory/map3d.npz``), checking its format version and fields."""
    folder = Path(directory)
    if not folder.exists():
        raise DepthError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise DepthError(f"{folder}: not a folder (expected a lidarslam map3d run folder holding {MAP3D_FILE})")
    path = folder / MAP3D_FILE
    if not path.is_file():
        raise DepthError(f"{path}: no such file (not a lidarslam map3d run folder, or written before maps were "
                         "saved)")  # fmt: skip
    arrays = _read_archive(path)
    header = _header(path, arrays)
    return _assemble(path, arrays, header["config"])


def _concatenate(parts: list[FloatArray]) -> tuple[FloatArray, NDArray[np.int64]]:
    """Ragged (n_k, 3) arrays as one (sum n_k, 3) array and its (K + 1,) offsets."""
    return concatenate_ragged(parts, 3)


def _read_archive(path: Path) -> dict[str, NDArray[Any]]:
    return read_archive(path, "3D map", DepthError)


def _header(path: Path, arrays: dict[str, NDArray[Any]]) -> dict[str, Any]:
    """The JSON header, checked: a lidarslam 3D map of a version this code reads, with a valid config."""
    header = read_header(path, arrays, MAP3D_FORMAT, MAP3D_FORMAT_VERSION, "3D map", DepthError)
    try:
        if not isinstance(header["config"], dict):
            raise DepthError(f"expected a mapping, got {type(header['config']).__name__}")
        config_from_dict(header["config"])
    except LidarSlamError as err:
        raise DepthError(f"{path}: malformed field 'config': {err}") from err
    return header


def _field(path: Path, arrays: dict[str, NDArray[Any]], name: str, shape: tuple[int | None, ...],
           kinds: str = "f") -> NDArray[Any]:  # fmt: skip
    return checked_field(path, arrays, name, shape, kinds, DepthError)


def _offsets(path: Path, arrays: dict[str, NDArray[Any]], name: str, n_keyframes: int, n_rows: int) -> list[int]:
    return checked_offsets(path, arrays, name, n_keyframes, n_rows, DepthError)


def _keyframes(path: Path, arrays: dict[str, NDArray[Any]]) -> tuple[Keyframe, ...]:
    """The keyframes from their checked arrays (views into the archive's arrays: nothing is copied)."""
    frame_index = _field(path, arrays, "kf_frame_index", (None,), "i")
    k = len(frame_index)
    if k == 0:
        raise DepthError(f"{path}: malformed field 'kf_frame_index': the map holds no keyframes")
    session = _field(path, arrays, "kf_session", (k,), "i")
    stamp = _field(path, arrays, "kf_stamp", (k,))
    pose = _field(path, arrays, "kf_pose", (k, 4, 4))
    scale = _field(path, arrays, "kf_scale", (k,))
    K = _field(path, arrays, "kf_K", (k, 3, 3))
    depth_shape = _field(path, arrays, "kf_depth_shape", (k, 2), "i")
    depth = _field(path, arrays, "kf_depth", (None,))
    points = _field(path, arrays, "kf_points", (None, 3))
    map_points = _field(path, arrays, "kf_map_points", (None, 3))
    po = _offsets(path, arrays, "kf_points_offsets", k, len(points))
    mo = _offsets(path, arrays, "kf_map_points_offsets", k, len(map_points))
    if (session < 0).any():
        raise DepthError(f"{path}: malformed field 'kf_session': negative session numbers")
    if (depth_shape < 0).any() or int(np.prod(depth_shape, axis=1).sum()) != len(depth):
        raise DepthError(f"{path}: malformed field 'kf_depth': {len(depth)} values where 'kf_depth_shape' names "
                         f"{int(np.prod(depth_shape, axis=1).sum())}")  # fmt: skip
    do = np.concatenate([[0], np.cumsum(np.prod(depth_shape, axis=1))]).tolist()
    if depth.dtype != np.float32:
        depth = depth.astype(np.float32)
    return tuple(
        Keyframe(int(frame_index[n]), float(stamp[n]), pose[n], points[po[n]:po[n + 1]],
                 map_points[mo[n]:mo[n + 1]], depth[do[n]:do[n + 1]].reshape(depth_shape[n]), K[n],
                 float(scale[n]), int(session[n]))
        for n in range(k)
    )  # fmt: skip


def _edges(path: Path, arrays: dict[str, NDArray[Any]], k: int) -> tuple[Edge, ...]:
    ij = _field(path, arrays, "edge_ij", (None, 2), "i")
    e = len(ij)
    T_i_j = _field(path, arrays, "edge_T_i_j", (e, 4, 4))
    sigmas = _field(path, arrays, "edge_sigmas", (e, 6))
    kind = _field(path, arrays, "edge_kind", (e,), "U")
    if e and (ij.min() < 0 or ij.max() >= k):
        raise DepthError(f"{path}: malformed field 'edge_ij': keyframe indices outside 0..{k - 1}")
    if e and (sigmas <= 0).any():
        raise DepthError(f"{path}: malformed field 'edge_sigmas': sigmas must be positive")
    unknown = sorted(set(kind.tolist()) - set(EDGE_KINDS))
    if unknown:
        raise DepthError(f"{path}: malformed field 'edge_kind': {unknown[0]!r} is neither "
                         f"{' nor '.join(EDGE_KINDS)}")  # fmt: skip
    return tuple(Edge(int(a), int(b), T_i_j[n], sigmas[n], loop=str(kind[n]) == "loop")
                 for n, (a, b) in enumerate(ij.tolist()))  # fmt: skip


def _assemble(path: Path, arrays: dict[str, NDArray[Any]], config: dict[str, Any]) -> SavedMap3D:
    """The map from its checked arrays."""
    keyframes = _keyframes(path, arrays)
    return SavedMap3D(dict(config), keyframes, _edges(path, arrays, len(keyframes)))
