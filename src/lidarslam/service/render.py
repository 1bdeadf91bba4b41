"""Map artefacts rendered from a session's checkpointed pipeline, as bytes for HTTP downloads, with a small cache.

Formats: TUM trajectory, binary PLY points (``map.ply``), PLY triangle mesh (``mesh.ply``), ROS ``map_server``
PGM + YAML (trinary: 0 occupied, 254 free, 205 unknown; row 0 is the top, i.e. the largest y) and PNG (2D only).
"""

from __future__ import annotations

import io
import pickle
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.service.codec import UploadError
from lidarslam.service.db import Database
from lidarslam.service.pipeline_base import GridPipeline, MeshPipeline, Pipeline
from lidarslam.service.store import load_checkpoint

OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196
MEDIA_TYPES = {
    "trajectory.tum": "text/plain; charset=utf-8",
    "map.ply": "application/octet-stream",
    "mesh.ply": "application/octet-stream",
    "map.pgm": "image/x-portable-graymap",
    "map.yaml": "text/yaml; charset=utf-8",
    "map.png": "image/png",
}


def ply_points(points: NDArray[np.float64]) -> bytes:
    """Binary little-endian PLY of (N, 3) points as float32 x, y, z."""
    from lidarslam.io.pointcloud import ply_cloud

    buf = io.BytesIO()
    ply_cloud(np.asarray(points, dtype=np.float64).reshape(-1, 3), comment="lidarslam map").write(buf)
    return buf.getvalue()


def ply_mesh(vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> bytes:
    """Binary little-endian PLY of a triangle mesh: vertices (V, 3) metres, triangles (F, 3) vertex indices.

    float32 x y z per vertex, ``list uchar int vertex_indices`` per face, as Open3D and CloudCompare read it.
    trimesh writes it, not plyfile: plyfile writes list properties row by row (280 ms for 200k faces, trimesh 30).
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices=np.asarray(vertices, dtype=np.float64).reshape(-1, 3),
                           faces=np.asarray(triangles, dtype=np.int64).reshape(-1, 3), process=False, validate=False)
    data = mesh.export(file_type="ply", encoding="binary")
    if not isinstance(data, bytes):
        raise UploadError("trimesh returned no PLY bytes for the mesh", 500)
    return data


def grid_image(grid: Any) -> NDArray[np.uint8]:
    """(H, W) uint8 map_server image of an OccupancyGrid: row 0 is the top (largest y)."""
    p = np.asarray(grid.probabilities())
    observed = np.asarray(grid.observed())
    img = np.full(p.shape, 205, dtype=np.uint8)
    img[observed & (p >= OCCUPIED_THRESH)] = 0
    img[observed & (p <= FREE_THRESH)] = 254
    return np.ascontiguousarray(img[::-1])


def grid_yaml(grid: Any, image: str = "map.pgm") -> bytes:
    ox, oy = grid.origin
    return (
        f"image: {image}\nresolution: {float(grid.resolution_m):.6f}\norigin: [{float(ox):.6f}, {float(oy):.6f}, 0.0]\n"
        f"negate: 0\noccupied_thresh: {OCCUPIED_THRESH}\nfree_thresh: {FREE_THRESH}\n"
        f"width: {grid.shape[1]}\nheight: {grid.shape[0]}\n"
    ).encode()


def pgm(img: NDArray[np.uint8]) -> bytes:
    """Binary (P5) 8-bit PGM of an (H, W) uint8 image (Pillow)."""
    return _greyscale(img, "PPM")


def png(img: NDArray[np.uint8]) -> bytes:
    """8-bit greyscale PNG of an (H, W) uint8 image (Pillow)."""
    return _greyscale(img, "PNG")


def _greyscale(img: NDArray[np.uint8], fmt: str) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8)).save(buf, format=fmt)  # (H, W) uint8 is mode L
    return buf.getvalue()


def tum_bytes(trajectory: Any) -> bytes:
    from lidarslam.io.tum import write_tum

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trajectory.tum"
        write_tum(path, trajectory)
        return path.read_bytes()


def mesh_bytes(mesh: Any) -> bytes:
    """PLY of whatever mesh the mapper returns: an Open3D TriangleMesh or an object/tuple (vertices, triangles)."""
    if hasattr(mesh, "vertices") and hasattr(mesh, "triangles"):
        return ply_mesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles))
    if isinstance(mesh, tuple) and len(mesh) == 2:
        return ply_mesh(np.asarray(mesh[0]), np.asarray(mesh[1]))
    raise UploadError(f"the mapper returned a mesh of unknown type {type(mesh).__name__}", 500)


def render(pipeline: Pipeline, name: str) -> bytes:
    """One artefact (a key of MEDIA_TYPES) of the pipeline; UploadError 404 for one its kind does not have."""
    if name == "trajectory.tum":
        return tum_bytes(pipeline.trajectory())
    if name == "map.ply":
        return ply_points(pipeline.map_points())
    if name == "mesh.ply":
        if not isinstance(pipeline, MeshPipeline):
            raise UploadError("meshes exist for depth sessions only", 404)
        return mesh_bytes(pipeline.mesh())
    if name in ("map.pgm", "map.png", "map.yaml"):
        if not isinstance(pipeline, GridPipeline):
            raise UploadError("occupancy grids exist for lidar2d sessions only", 404)
        grid = pipeline.occupancy_grid()
        if name == "map.yaml":
            return grid_yaml(grid)
        img = grid_image(grid)
        return pgm(img) if name == "map.pgm" else png(img)
    raise UploadError(f"unknown artefact {name!r}; one of {sorted(MEDIA_TYPES)}", 404)


class ArtefactCache:
    """Renders artefacts from the newest checkpoint of a session, caching pipelines and bytes by checkpoint seq."""

    def __init__(self, db: Database, size: int = 16) -> None:
        self.db = db
        self._pipelines: OrderedDict[str, tuple[int, Pipeline]] = OrderedDict()
        self._bytes: OrderedDict[tuple[str, int, str], bytes] = OrderedDict()
        self._size = size
        self._lock = threading.Lock()
        self._render_lock = threading.Lock()

    def get(self, sid: str, name: str, *, fallback: Callable[[], bytes] | None = None) -> tuple[int, bytes]:
        """(checkpoint seq, bytes); raises UploadError 404 when nothing was processed yet."""
        ck = load_checkpoint(self.db, sid)
        if ck is None:
            if fallback is not None:
                return -1, fallback()
            raise UploadError(
                f"session {sid} has no processed frame yet; try again once frames_processed > 0", 404
            )
        seq, state = ck
        key = (sid, seq, name)
        with self._lock:
            hit = self._bytes.get(key)
        if hit is not None:
            return seq, hit
        # One render at a time: rendering is CPU-heavy and must not starve the upload path.
        with self._render_lock:
            with self._lock:
                cached = self._pipelines.get(sid)
            if cached is not None and cached[0] == seq:
                pipeline = cached[1]
            else:
                try:
                    pipeline = pickle.loads(state)
                except Exception as err:  # a checkpoint of another code version; the worker rebuilds it
                    raise UploadError(
                        f"the map of session {sid} was saved by another version of lidarslam ({err}); it is rebuilt"
                        " when the worker next processes this session",
                        409,
                    ) from err
                with self._lock:
                    self._pipelines[sid] = (seq, pipeline)
                    while len(self._pipelines) > 4:
                        self._pipelines.popitem(last=False)
            data = render(pipeline, name)
        with self._lock:
            self._bytes[key] = data
            while len(self._bytes) > self._size:
                self._bytes.popitem(last=False)
        return seq, data

    def forget(self, sid: str | None = None) -> None:
        with self._lock:
            if sid is None:
                self._pipelines.clear()
                self._bytes.clear()
                return
            self._pipelines.pop(sid, None)
            for key in [k for k in self._bytes if k[0] == sid]:
                del self._bytes[key]
