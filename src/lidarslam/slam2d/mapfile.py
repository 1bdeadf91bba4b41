"""A 2D map that loads back: ``slam.saved_map().save(dir)``, then ``load_map2d(dir)``.

Everything needed to localize in the map or continue it: the config, every keyframe (scan index, stamp,
optimised pose ``T_world_kf``, its map points and normals and its full scan in its own frame, the laser
origin) and the pose graph's edges.

The file is ``DIR/map2d.npz``, a plain numpy archive read with ``allow_pickle=False``:

- ``header``: a 0-d unicode array, JSON ``{"format": "lidarslam.map2d", "version": 1, "config": {...}}``
  (``config`` as :meth:`Slam2DConfig.to_dict` gives it);
- per keyframe (K of them): ``kf_scan_index`` (K,) int64, ``kf_stamp`` (K,) float64 seconds,
  ``kf_pose`` (K, 3) x, y metres, theta radians, ``kf_laser_origin`` (K, 2) metres (keyframe frame);
- ragged per-keyframe arrays, concatenated in keyframe order with (K + 1,) int64 offsets (keyframe k owns
  rows ``offsets[k]:offsets[k + 1]``): ``kf_points`` / ``kf_normals`` (P, 2) with ``kf_points_offsets``,
  ``kf_full_points`` (F, 2) with ``kf_full_points_offsets``;
- per edge (E of them): ``edge_ij`` (E, 2) int64 keyframe indices, ``edge_T_i_j`` (E, 3) x, y, theta,
  ``edge_information`` (E, 3, 3), ``edge_kind`` (E,) unicode, ``edge_robust_k`` (E,) float64 (0: no Huber).

A version this code does not read, a foreign or damaged file, or a field of the wrong shape is one
:class:`SlamError` line naming the file and what is wrong.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ConfigError, SlamError, WriterError
from lidarslam.geometry import SE2
from lidarslam.io.map_archive import (
    checked_field,
    checked_offsets,
    concatenate_ragged,
    read_archive,
    read_header,
)
from lidarslam.slam2d.config import Slam2DConfig
from lidarslam.slam2d.graph import Edge
from lidarslam.slam2d.grid import OccupancyGrid, build_occupancy_grid

FloatArray = NDArray[np.float64]

MAP2D_FORMAT_VERSION = 1
MAP2D_FILE = "map2d.npz"
MAP2D_FORMAT = "lidarslam.map2d"


@dataclass(frozen=True)
class MapKeyframe:
    """One keyframe of a saved map; points, normals and the full scan in the keyframe's own frame."""

    scan_index: int
    stamp: float
    pose: SE2  # T_world_kf, optimised
    points: FloatArray  # (N, 2) metres, the map points (thinned on the map voxel)
    normals: FloatArray  # (N, 2) unit normals of the points
    full_points: FloatArray  # (M, 2) metres, the whole scan (for the occupancy grid)
    laser_origin: FloatArray  # (2,) metres


@dataclass(frozen=True)
class SavedMap2D:
    """A 2D map as saved by :meth:`save` and read by :func:`load_map2d` (see the module docstring)."""

    config: dict[str, Any]
    keyframes: tuple[MapKeyframe, ...]
    edges: tuple[Edge, ...]
    version: int = MAP2D_FORMAT_VERSION

    def keyframe_poses(self) -> list[SE2]:
        """The optimised keyframe poses ``T_world_kf``, in keyframe order."""
        return [kf.pose for kf in self.keyframes]

    def world_points(self) -> FloatArray:
        """(N, 2) float64 metres: every keyframe's map points in the world frame at its optimised pose."""
        return np.concatenate([kf.pose.apply(kf.points) for kf in self.keyframes]).reshape(-1, 2)

    def occupancy_grid(self) -> OccupancyGrid:
        """The log-odds occupancy grid of every keyframe's full scan at its pose (the map's grid config)."""
        poses = self.keyframe_poses()
        origins = [T.apply(kf.laser_origin[None, :])[0] for T, kf in zip(poses, self.keyframes, strict=True)]
        clouds = [T.apply(kf.full_points) for T, kf in zip(poses, self.keyframes, strict=True)]
        return build_occupancy_grid(origins, clouds, self.slam2d_config().grid)

    def slam2d_config(self) -> Slam2DConfig:
        """The config the map was made with."""
        return Slam2DConfig.from_dict(self.config, source="map config")

    def save(self, directory: str | Path) -> Path:
        """Write ``directory/map2d.npz`` (the folder is created); returns the file's path."""
        path = Path(directory) / MAP2D_FILE
        header = {"format": MAP2D_FORMAT, "version": self.version, "config": self.config}
        kfs, edges = self.keyframes, self.edges
        points, points_offsets = _concatenate([kf.points for kf in kfs])
        full, full_offsets = _concatenate([kf.full_points for kf in kfs])
        arrays: dict[str, Any] = {  # Any: savez's keyword arguments include allow_pickle
            "header": np.array(json.dumps(header)),
            "kf_scan_index": np.array([kf.scan_index for kf in kfs], dtype=np.int64),
            "kf_stamp": np.array([kf.stamp for kf in kfs], dtype=np.float64),
            "kf_pose": np.array([kf.pose.as_vector() for kf in kfs], dtype=np.float64).reshape(-1, 3),
            "kf_laser_origin": np.array([kf.laser_origin for kf in kfs], dtype=np.float64).reshape(-1, 2),
            "kf_points": points,
            "kf_normals": _concatenate([kf.normals for kf in kfs])[0],
            "kf_points_offsets": points_offsets,
            "kf_full_points": full,
            "kf_full_points_offsets": full_offsets,
            "edge_ij": np.array([(e.i, e.j) for e in edges], dtype=np.int64).reshape(-1, 2),
            "edge_T_i_j": np.array([e.T_i_j.as_vector() for e in edges], dtype=np.float64).reshape(-1, 3),
            "edge_information": np.array([e.information for e in edges], dtype=np.float64).reshape(-1, 3, 3),
            "edge_kind": np.array([e.kind for e in edges], dtype=np.str_),
            "edge_robust_k": np.array([e.robust_k for e in edges], dtype=np.float64),
        }
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with path.open("wb") as f:
                np.savez(f, **arrays)  # no object arrays: nothing is pickled
        except OSError as err:
            raise WriterError(f"{path}: cannot write the map: {err.strerror}") from err
        return path


def load_map2d(directory: str | Path) -> SavedMap2D:
    """Read the map a run folder holds (``directory/map2d.npz``), checking its format version and fields."""
    folder = Path(directory)
    if not folder.exists():
        raise SlamError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise SlamError(f"{folder}: not a folder (expected a run folder holding {MAP2D_FILE})")
    path = folder / MAP2D_FILE
    if not path.is_file():
        raise SlamError(f"{path}: no such file (not a lidarslam 2D map folder, or written before maps were saved)")
    arrays = _read_archive(path)
    header = _header(path, arrays)
    return _assemble(path, arrays, header["config"])


def _concatenate(parts: list[FloatArray]) -> tuple[FloatArray, NDArray[np.int64]]:
    """Ragged (n_k, 2) arrays as one (sum n_k, 2) array and its (K + 1,) offsets."""
    return concatenate_ragged(parts, 2)


def _read_archive(path: Path) -> dict[str, NDArray[Any]]:
    return read_archive(path, "2D map", SlamError)


def _header(path: Path, arrays: dict[str, NDArray[Any]]) -> dict[str, Any]:
    """The JSON header, checked: a lidarslam 2D map of a version this code reads, with a valid config."""
    header = read_header(path, arrays, MAP2D_FORMAT, MAP2D_FORMAT_VERSION, "2D map", SlamError)
    try:
        Slam2DConfig.from_dict(header["config"], source="config")
    except ConfigError as err:
        raise SlamError(f"{path}: malformed field 'config': {err}") from err
    return header


def _field(path: Path, arrays: dict[str, NDArray[Any]], name: str, shape: tuple[int | None, ...],
           kinds: str = "f") -> NDArray[Any]:  # fmt: skip
    return checked_field(path, arrays, name, shape, kinds, SlamError)


def _offsets(path: Path, arrays: dict[str, NDArray[Any]], name: str, n_keyframes: int, n_rows: int) -> list[int]:
    return checked_offsets(path, arrays, name, n_keyframes, n_rows, SlamError)


def _assemble(path: Path, arrays: dict[str, NDArray[Any]], config: dict[str, Any]) -> SavedMap2D:
    """The map from its checked arrays."""
    scan_index = _field(path, arrays, "kf_scan_index", (None,), "i")
    k = len(scan_index)
    if k == 0:
        raise SlamError(f"{path}: malformed field 'kf_scan_index': the map holds no keyframes")
    stamp = _field(path, arrays, "kf_stamp", (k,))
    pose = _field(path, arrays, "kf_pose", (k, 3))
    origin = _field(path, arrays, "kf_laser_origin", (k, 2))
    points = _field(path, arrays, "kf_points", (None, 2))
    normals = _field(path, arrays, "kf_normals", (len(points), 2))
    full = _field(path, arrays, "kf_full_points", (None, 2))
    po = _offsets(path, arrays, "kf_points_offsets", k, len(points))
    fo = _offsets(path, arrays, "kf_full_points_offsets", k, len(full))
    ij = _field(path, arrays, "edge_ij", (None, 2), "i")
    e = len(ij)
    T_i_j = _field(path, arrays, "edge_T_i_j", (e, 3))
    information = _field(path, arrays, "edge_information", (e, 3, 3))
    kind = _field(path, arrays, "edge_kind", (e,), "U")
    robust_k = _field(path, arrays, "edge_robust_k", (e,))
    if e and (ij.min() < 0 or ij.max() >= k):
        raise SlamError(f"{path}: malformed field 'edge_ij': keyframe indices outside 0..{k - 1}")
    keyframes = tuple(
        MapKeyframe(int(scan_index[n]), float(stamp[n]), SE2(*pose[n].tolist()), points[po[n]:po[n + 1]],
                    normals[po[n]:po[n + 1]], full[fo[n]:fo[n + 1]], origin[n])
        for n in range(k)
    )  # fmt: skip
    edges = tuple(
        Edge(int(a), int(b), SE2(*t), information[n], str(kind[n]), float(robust_k[n]))
        for n, ((a, b), t) in enumerate(zip(ij.tolist(), T_i_j.tolist(), strict=True))
    )
    return SavedMap2D(dict(config), keyframes, edges)
