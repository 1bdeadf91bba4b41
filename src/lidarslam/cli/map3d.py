"""``lidarslam map3d CAPTURE --out DIR`` (``eval clouds`` lives in :mod:`lidarslam.cli.evaluate`).

A thin shell over :func:`lidarslam.depth3d.pipeline.run_capture`: read the capture, map it with a progress
bar, write the run folder (trajectory.tum, map.ply, mesh.ply with --mesh, metrics.json, config.json).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from lidarslam.cli.app import app
from lidarslam.cli.jsonout import json_safe
from lidarslam.errors import ConfigError, WriterError


def load_mapper_config(path: Path | None) -> Any:
    """A MapperConfig from a JSON or TOML file (missing keys keep defaults)."""
    from lidarslam.configfile import read_config_file
    from lidarslam.depth3d.config import MapperConfig, config_from_dict

    if path is None:
        return MapperConfig()
    data = read_config_file(path)
    return config_from_dict(data.get("mapper", data))


@app.command("map3d")
def map3d_command(
    capture: Annotated[Path, typer.Argument(
        help="A depth capture folder (Stray export, ARKit dump, 7-Scenes, TUM RGB-D) or a ROS1 .bag / ROS2 bag.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (created).")],
    backend: Annotated[str | None, typer.Option(
        "--backend", help="small-gicp (default), small-gicp-vgicp, open3d-p2p, open3d-p2plane, or seed.")] = None,
    rate: Annotated[float | None, typer.Option("--rate", help="Use every k-th frame for about this rate, Hz.")] = None,
    config: Annotated[Path | None, typer.Option("--config", help="JSON or TOML mapper config.")] = None,
    mesh: Annotated[bool, typer.Option("--mesh", help="Also write a TSDF mesh (mesh.ply, or mesh.obj).")] = False,
    mesh_format: Annotated[str, typer.Option(
        "--mesh-format", help="File format of the mesh: ply or obj (Wavefront, for Blender/MeshLab).")] = "ply",
    no_imu: Annotated[bool, typer.Option("--no-imu", help="Ignore imu.csv (no gyro prior).")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the metrics as JSON.")] = False,
    depth_topic: Annotated[str | None, typer.Option(
        "--depth-topic", help="ROS bags: the depth image topic (default: the only 16UC1/32FC1 one).")] = None,
) -> None:
    """3D mapping of depth frames: trajectory, point map, mesh and metrics against the capture's own poses."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from lidarslam.depth3d.config import config_to_dict, for_backend
    from lidarslam.depth3d.pipeline import evaluate_run, run_capture
    from lidarslam.io.depth_registry import read_capture
    from lidarslam.io.pointcloud import write_ply
    from lidarslam.io.tum import write_tum

    if mesh_format not in ("ply", "obj"):
        raise ConfigError(f"--mesh-format: ply or obj, got {mesh_format!r}")
    cfg = load_mapper_config(config)
    if backend is not None:
        cfg = for_backend(backend, cfg)
    if depth_topic is not None:
        from lidarslam.io.rosbag_depth import read_depth_rosbag

        cap = read_depth_rosbag(capture, depth_topic=depth_topic).subsampled(rate)
    else:
        cap = read_capture(capture).subsampled(rate)
    start = time.perf_counter()
    with Progress(TextColumn("[bold]map3d[/bold]"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[rate]:>6.1f} frames/s"), TimeRemainingColumn(),
                  disable=as_json, transient=True) as progress:
        task = progress.add_task("frames", total=len(cap.frames), rate=0.0)

        def tick(done: int, total: int) -> None:
            if done % 5 == 0 or done == total:
                progress.update(task, completed=done, rate=done / max(time.perf_counter() - start, 1e-9))

        result = run_capture(cap, cfg, use_imu=not no_imu, on_frame=tick)
    metrics = evaluate_run(result, cap)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise WriterError(f"{out}: cannot create output folder: {err.strerror}") from err
    write_tum(out / "trajectory.tum", result.mapper.trajectory())
    map_points = result.mapper.map_points()
    write_ply(out / "map.ply", map_points)
    metrics["map_points"] = len(map_points)
    if mesh:
        import open3d as o3d

        tri = result.mapper.mesh()
        mesh_path = out / f"mesh.{mesh_format}"
        written = o3d.io.write_triangle_mesh(str(mesh_path), tri)  # type: ignore[arg-type]
        if not written:
            raise WriterError(f"{mesh_path}: Open3D could not write the mesh")
        metrics["mesh_vertices"] = len(tri.vertices)
        metrics["mesh_triangles"] = len(tri.triangles)
    (out / "config.json").write_text(json.dumps(config_to_dict(cfg), indent=2) + "\n")
    (out / "metrics.json").write_text(json.dumps(json_safe(metrics), indent=2, allow_nan=False) + "\n")
    if as_json:
        typer.echo(json.dumps(json_safe(metrics), allow_nan=False))
        return
    line = f"{metrics['frames']} frames, {metrics['frames_per_s']:.1f} frames/s, {metrics['lost_frames']} lost"
    if "ate_rmse_m" in metrics:
        line += f", ATE {100 * metrics['ate_rmse_m']:.1f} cm, end drift {100 * metrics['end_drift_m']:.1f} cm"
    typer.echo(f"{line} -> {out}")
