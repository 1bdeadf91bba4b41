"""The run folder of a 3D mapping run: trajectory.tum, map.ply, the mesh (with ``mesh_format``), map_trajectory.png
(with ``plot``), map3d.npz (the map that loads back: :mod:`lidarslam.depth3d.mapfile`), config.json and
metrics.json, and when the capture has its device's poses reference.tum and map_reference.ply (the same keyframes
at those poses); written whole or not at all (:mod:`lidarslam.runs.folder`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d.config import MapperConfig, config_to_dict
from lidarslam.depth3d.mapper_base import DepthMapper
from lidarslam.errors import WriterError
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io.pointcloud import write_ply
from lidarslam.io.tum import write_tum
from lidarslam.runs.folder import staged_run_folder, write_json
from lidarslam.types.depth import Capture

if TYPE_CHECKING:  # Open3D (0.7 s to import) only when a mesh is asked for
    import open3d as o3d

MAP3D_FILES = ("trajectory.tum", "reference.tum", "map.ply", "map_reference.ply", "mesh.ply", "mesh.obj", "mesh.mtl",
               "map_trajectory.png", "config.json", "metrics.json", "map3d.npz")


def write_map3d_run(out: Path, mapper: DepthMapper, cap: Capture, metrics: dict[str, Any], cfg: MapperConfig, *,
                    map_points: NDArray[np.float64], reference_map: NDArray[np.float64] | None,
                    mesh_format: str | None, plot: bool) -> o3d.geometry.TriangleMesh | None:
    """Write the run folder (``metrics`` gains map_points, mesh_vertices/triangles and partial); the mesh written,
    if any (for an MCAP file of the run)."""
    with staged_run_folder(out, outputs=MAP3D_FILES) as stage:
        write_tum(stage / "trajectory.tum", mapper.trajectory())
        if isinstance(cap.reference, Trajectory) and len(cap.reference):  # the device's own poses, for eval ate
            write_tum(stage / "reference.tum", cap.reference)
        write_ply(stage / "map.ply", map_points)
        metrics["map_points"] = len(map_points)
        if reference_map is not None:  # the same keyframes at the reference's poses: compare its crispness
            write_ply(stage / "map_reference.ply", reference_map)
        tri = None
        if mesh_format is not None:
            import open3d as o3d

            tri = mapper.mesh()
            mesh_path = stage / f"mesh.{mesh_format}"
            written = o3d.io.write_triangle_mesh(str(mesh_path), tri)  # type: ignore[arg-type]
            if not written:
                raise WriterError(f"{out / mesh_path.name}: Open3D could not write the mesh")
            metrics["mesh_vertices"] = len(tri.vertices)
            metrics["mesh_triangles"] = len(tri.triangles)
        if plot:  # matplotlib only when asked
            from lidarslam.viz.map3d_plots import plot_map3d_top

            plot_map3d_top(stage / "map_trajectory.png", map_points, mapper.trajectory(),
                           reference=cap.reference if isinstance(cap.reference, Trajectory) else None,
                           title=f"{cap.name}: {len(map_points)} points, {metrics['frames']} frames")  # fmt: skip
        metrics["partial"] = False
        if cfg.mode == "default":  # the map that loads back (lidarslam.depth3d.mapfile; the seed keeps none)
            mapper.saved_map().save(stage)
        (stage / "config.json").write_text(json.dumps(config_to_dict(cfg), indent=2) + "\n")
        write_json(stage / "metrics.json", metrics)
    return tri
