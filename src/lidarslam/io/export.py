"""Export formats people use beside PLY and TUM: point maps as PCD (Open3D) and LAS/LAZ (laspy, LAZ through
lazrs), meshes as glTF/GLB (trimesh), trajectories as KITTI poses; and the conversion of a finished run folder.

No format is written by hand: each goes through the library that the field reads it with. KITTI is the text format
of the odometry benchmark: one line per pose, the 3x4 top of ``T_world_body`` row-major, with the stamps in a
``times.txt`` beside it as the benchmark keeps them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ReaderError, WriterError
from lidarslam.geometry.trajectory import Trajectory

FloatArray = NDArray[np.float64]
LAS_SCALE_M = 1e-4  # LAS stores integers: 0.1 mm steps


def _points(points_m: FloatArray, path: Path) -> FloatArray:
    p = np.asarray(points_m, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise WriterError(f"{path}: points must be (N, 3), got {p.shape}")
    return p


def write_pcd_open3d(path: str | Path, points_m: FloatArray) -> None:
    """(N, 3) metres as a binary PCD (Open3D): :func:`lidarslam.io.pointcloud.write_pcd`."""
    from lidarslam.io.pointcloud import write_pcd

    write_pcd(path, points_m)


def write_las(path: str | Path, points_m: FloatArray) -> None:
    """(N, 3) metres as LAS 1.4 (point format 6), or LAZ when the name ends in ``.laz`` (lazrs)."""
    import laspy

    p = Path(path)
    pts = _points(points_m, p)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.full(3, LAS_SCALE_M)
    header.offsets = np.floor(pts.min(axis=0)) if len(pts) else np.zeros(3)
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    try:
        las.write(str(p))
    except (OSError, laspy.errors.LaspyException) as err:
        raise WriterError(f"{p}: cannot write LAS/LAZ: {err}") from err


def read_mesh(path: str | Path) -> tuple[FloatArray, NDArray[np.int64], NDArray[np.uint8] | None]:
    """(vertices (V, 3) metres, triangles (F, 3), vertex colours (V, 4) uint8 or None) of a PLY/OBJ mesh."""
    import trimesh

    p = Path(path)
    try:
        mesh = trimesh.load(str(p), force="mesh", process=False)
    except Exception as err:  # trimesh raises assorted errors on corrupt files
        raise ReaderError(f"{p}: not a readable mesh: {err}") from err
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ReaderError(f"{p}: not a readable mesh (no triangles)")
    colors = getattr(mesh.visual, "vertex_colors", None)
    return (np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64),
            None if colors is None or len(colors) != len(mesh.vertices) else np.asarray(colors, np.uint8))


def write_gltf(path: str | Path, vertices_m: FloatArray, triangles: NDArray[np.int64],
               vertex_colors: NDArray[np.uint8] | None = None) -> None:
    """A triangle mesh as binary glTF (``.glb``) or as one self-contained ``.gltf`` (buffers embedded)."""
    import trimesh

    p = Path(path)
    mesh = trimesh.Trimesh(vertices=vertices_m, faces=triangles, vertex_colors=vertex_colors, process=False)
    try:
        if p.suffix.lower() == ".glb":
            glb = mesh.export(file_type="glb")
            if not isinstance(glb, bytes):
                raise WriterError(f"{p}: trimesh returned no GLB bytes")
            p.write_bytes(glb)
        else:
            files = trimesh.exchange.gltf.export_gltf(trimesh.Scene(mesh), embed_buffers=True)
            p.write_bytes(files["model.gltf"])
    except OSError as err:
        raise WriterError(f"{p}: cannot write glTF: {err.strerror}") from err


def write_kitti(path: str | Path, trajectory: Trajectory, *, times_path: str | Path | None = None) -> None:
    """KITTI poses: per line the 12 numbers of ``T_world_body[:3, :4]`` row-major; stamps in ``times_path``."""
    p = Path(path)
    rows = trajectory.poses[:, :3, :4].reshape(-1, 12)
    try:
        p.write_text("".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in rows))
        if times_path is not None:
            Path(times_path).write_text("".join(f"{t:.6f}\n" for t in trajectory.stamps))
    except OSError as err:
        raise WriterError(f"{p}: cannot write KITTI poses: {err.strerror}") from err


def read_kitti(path: str | Path) -> NDArray[np.float64]:
    """(N, 4, 4) poses of a KITTI poses file; a malformed line is a ReaderError naming it."""
    p = Path(path)
    poses = []
    for k, line in enumerate(p.read_text().splitlines(), start=1):
        try:
            values = [float(v) for v in line.split()]
        except ValueError as err:
            raise ReaderError(f"{p}:{k}: not a number in a KITTI pose line") from err
        if len(values) != 12:
            raise ReaderError(f"{p}:{k}: a KITTI pose line has 12 numbers, this one {len(values)}")
        T = np.eye(4)
        T[:3, :4] = np.reshape(values, (3, 4))
        poses.append(T)
    return np.array(poses).reshape(-1, 4, 4)


# --- a finished run folder --------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExportFormat:
    name: str
    source: str  # the run folder's file it converts
    target: str  # the file it writes
    convert: Callable[[Path, Path], None]


def _points_to(writer: Callable[[Path, FloatArray], None]) -> Callable[[Path, Path], None]:
    def convert(src: Path, dst: Path) -> None:
        from lidarslam.io.pointcloud import read_ply

        writer(dst, read_ply(src).points)

    return convert


def _mesh_to_gltf(src: Path, dst: Path) -> None:
    write_gltf(dst, *read_mesh(src))


def _tum_to_kitti(src: Path, dst: Path) -> None:
    from lidarslam.io.tum import read_tum

    write_kitti(dst, read_tum(src), times_path=dst.with_name("times.txt"))


EXPORT_FORMATS: dict[str, ExportFormat] = {f.name: f for f in (
    ExportFormat("pcd", "map.ply", "map.pcd", _points_to(write_pcd_open3d)),
    ExportFormat("las", "map.ply", "map.las", _points_to(write_las)),
    ExportFormat("laz", "map.ply", "map.laz", _points_to(write_las)),
    ExportFormat("glb", "mesh", "mesh.glb", _mesh_to_gltf),
    ExportFormat("gltf", "mesh", "mesh.gltf", _mesh_to_gltf),
    ExportFormat("kitti", "trajectory.tum", "trajectory.kitti", _tum_to_kitti),
)}


def _source(run_dir: Path, fmt: ExportFormat) -> Path | None:
    names = ("mesh.ply", "mesh.obj") if fmt.source == "mesh" else (fmt.source,)
    return next((run_dir / n for n in names if (run_dir / n).is_file()), None)


def export_run(run_dir: str | Path, formats: Sequence[str], *, out_dir: str | Path | None = None) -> list[Path]:
    """Convert a run folder of ``slam2d`` or ``map3d`` into ``formats`` (names of :data:`EXPORT_FORMATS`; empty:
    every one whose source the folder holds); written into ``out_dir`` (default the run folder). The files
    written, in order."""
    run = Path(run_dir)
    if not run.is_dir():
        raise ReaderError(f"{run}: no such run folder")
    if not (run / "metrics.json").is_file():
        raise ReaderError(f"{run}: not a finished run folder (no metrics.json)")
    unknown = [f for f in formats if f not in EXPORT_FORMATS]
    if unknown:
        raise ReaderError(f"{unknown[0]!r}: unknown export format (known: {', '.join(EXPORT_FORMATS)})")
    chosen = [EXPORT_FORMATS[f] for f in formats] or [f for f in EXPORT_FORMATS.values() if _source(run, f)]
    out = Path(out_dir) if out_dir is not None else run
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise WriterError(f"{out}: cannot create output folder: {err.strerror}") from err
    written = []
    for fmt in chosen:
        src = _source(run, fmt)
        if src is None:
            what = "mesh.ply or mesh.obj (map3d --mesh)" if fmt.source == "mesh" else fmt.source
            raise ReaderError(f"{run}: has no {what} to export as {fmt.name}")
        fmt.convert(src, out / fmt.target)
        written.append(out / fmt.target)
    return written
