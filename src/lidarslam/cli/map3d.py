"""``lidarslam map3d CAPTURE --out DIR`` (``eval clouds`` lives in :mod:`lidarslam.cli.evaluate`).

A thin shell over :func:`lidarslam.depth3d.pipeline.run_capture`: read the capture, map it with a progress
bar, write the run folder (trajectory.tum, map.ply, mesh.ply with --mesh, map_trajectory.png with --plot,
metrics.json, config.json, and when the capture has its device's poses reference.tum (them, at the frames' stamps,
for ``lidarslam eval ate``) and map_reference.ply (the same keyframes at them, for ``lidarslam eval clouds``'
crispness).
A frame that cannot be read is skipped with a warning naming it (``--on-bad-frame fail`` ends the run instead).

With ``--map DIR`` nothing is mapped: every frame is localized in DIR's map (an earlier run folder), see
:mod:`lidarslam.cli.localize3d`. With ``--continue DIR`` the capture extends DIR's map (its ``map3d.npz``, which
every run folder holds): it is first localized there within its first ``--localize-within`` frames (refused
otherwise), then mapped on with the saved keyframes and graph (:mod:`lidarslam.depth3d.continuation`); OUT is one
map of both, the trajectory the new capture's in the saved map's frame, and its ``map3d.npz`` continues again.

Ctrl-C writes nothing (``run_capture`` returns its mapper only at the end), prints one line and exits 130;
the folder is written whole or not at all (:mod:`lidarslam.runs.folder`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from lidarslam.cli.app import app
from lidarslam.cli.interrupt import INTERRUPTED, Interrupted
from lidarslam.cli.mcap_out import EncodingOption, McapOption, check_encoding, write_map3d_mcap
from lidarslam.cli.progress import progress_bar
from lidarslam.errors import ConfigError


def load_mapper_config(path: Path | None) -> Any:
    """A MapperConfig from a JSON or TOML file (missing keys keep defaults)."""
    from lidarslam.configfile import read_config_file
    from lidarslam.depth3d.config import MapperConfig, config_from_dict

    if path is None:
        return MapperConfig()
    data = read_config_file(path)
    return config_from_dict(data.get("mapper", data))


@app.command("map3d", short_help="3D mapping of depth frames: trajectory, point map, mesh.")
def map3d_command(
    capture: Annotated[Path, typer.Argument(metavar="CAPTURE",
        help="A depth capture folder (Stray export, ARKit dump, 3D Scanner App export, 7-Scenes, TUM RGB-D) or a ROS1 "
        ".bag / ROS2 bag.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (created).")],
    backend: Annotated[str | None, typer.Option(
        "--backend", help="Registration: small-gicp (default), small-gicp-vgicp, open3d-p2p, open3d-p2plane, or "
        "seed (point-to-point ICP against the whole map, as in Kazan's iPhone ICP SLAM, for comparison).")] = None,
    rate: Annotated[float | None, typer.Option(
        "--rate", help="Use every k-th frame, k chosen for about this many frames per second.")] = None,
    config: Annotated[Path | None, typer.Option("--config", help="JSON or TOML mapper config.")] = None,
    mesh: Annotated[bool, typer.Option("--mesh", help="Also write a TSDF mesh (mesh.ply, or mesh.obj).")] = False,
    mesh_format: Annotated[str, typer.Option(
        "--mesh-format", help="File format of the mesh: ply or obj (Wavefront, for Blender/MeshLab).")] = "ply",
    no_imu: Annotated[bool, typer.Option(
        "--no-imu", help="Ignore the capture's IMU samples (no gyroscope prior on the rotation).")] = False,
    plot: Annotated[bool, typer.Option(
        "--plot", help="Also write map_trajectory.png: the map seen from above, coloured by height, and the path.",
    )] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the metrics as JSON.")] = False,
    depth_topic: Annotated[str | None, typer.Option(
        "--depth-topic", help="ROS bags: the depth image topic (default: the only 16UC1/32FC1 one).")] = None,
    on_bad_frame: Annotated[str, typer.Option(
        "--on-bad-frame", help="A frame that cannot be read (corrupt, truncated, wrong size): skip (warn, count it "
        "in metrics.json, go on) or fail (end the run with its error).")] = "skip",
    mcap: Annotated[Path | None, McapOption] = None,
    mcap_encoding: Annotated[str, EncodingOption] = "foxglove",
    map_dir: Annotated[Path | None, typer.Option(
        "--map", help="Localization only: every frame localized in this map3d run folder's map, no initial pose, "
        "the map unchanged (writes trajectory.tum and localization.json).")] = None,
    continue_dir: Annotated[Path | None, typer.Option(
        "--continue", help="Extend this map3d run folder's map (its map3d.npz) with the capture, first localized in "
        "it: OUT holds the one map of both, the capture's trajectory in the saved map's frame.")] = None,
    localize_within: Annotated[int, typer.Option(
        "--localize-within", min=1, help="With --continue: the frames the capture may take to be localized in the "
        "map before it is refused.")] = 10,
) -> None:
    """3D mapping of depth frames: trajectory, point map, mesh and metrics against the capture's own poses."""
    from lidarslam.runs.folder import json_safe

    if map_dir is not None and continue_dir is not None:
        raise ConfigError("--map and --continue: one or the other (--map localizes in a map, --continue extends it)")
    if map_dir is not None:  # lidarslam.cli.localize3d
        from lidarslam.cli.localize3d import check_localize_options, localize_capture

        check_localize_options({"--backend": backend is not None, "--config": config is not None, "--mesh": mesh,
                                "--plot": plot, "--no-imu": no_imu, "--mcap": mcap is not None})  # fmt: skip
        localize_capture(capture, map_dir, out, rate=rate, depth_topic=depth_topic, as_json=as_json)
        return
    if mesh_format not in ("ply", "obj"):
        raise ConfigError(f"--mesh-format: ply or obj, got {mesh_format!r}")
    if on_bad_frame not in ("skip", "fail"):
        raise ConfigError(f"--on-bad-frame: skip or fail, got {on_bad_frame!r}")
    check_encoding(mcap_encoding)
    cfg, continued = _config_and_map(config, backend, continue_dir, localize_within)
    try:
        metrics = _map_and_write(capture, out, cfg, rate=rate, mesh_format=mesh_format if mesh else None,
                                 use_imu=not no_imu, depth_topic=depth_topic, show_progress=not as_json,
                                 on_bad_frame=on_bad_frame, plot=plot, mcap=(mcap, mcap_encoding),
                                 continued=continued)  # fmt: skip
    except KeyboardInterrupt:
        raise Interrupted(f"{INTERRUPTED}: nothing written") from None
    typer.echo(json.dumps(json_safe(metrics), allow_nan=False) if as_json else f"{_summary(metrics)} -> {out}")


def _config_and_map(config: Path | None, backend: str | None, continue_dir: Path | None,
                    localize_within: int) -> tuple[Any, tuple[Any, Path, int] | None]:
    """The mapper config (``--config``, or with ``--continue`` the saved map's own, whose voxels made the saved
    clouds; then ``--backend``) and, with ``--continue``, (the saved map, its folder, frames to localize within)."""
    continued = None
    if continue_dir is not None:
        from lidarslam.depth3d.mapfile import load_map3d

        refused = [name for name, on in (("--backend", backend is not None), ("--config", config is not None)) if on]
        if refused:
            raise ConfigError(f"{', '.join(refused)}: not with --continue (the saved map's own config is used)")
        continued = (load_map3d(continue_dir), continue_dir, localize_within)
        cfg = continued[0].mapper_config()
    else:
        cfg = load_mapper_config(config)
    if backend is not None:
        from lidarslam.depth3d.config import for_backend

        cfg = for_backend(backend, cfg)
    return cfg, continued


def _summary(metrics: dict[str, Any]) -> str:
    """The one line a run prints: frames, rate, lost and bad frames, ATE, and what a continued map joined."""
    line = f"{metrics['frames']} frames, {metrics['frames_per_s']:.1f} frames/s, {metrics['lost_frames']} lost"
    if metrics.get("bad_frames"):
        line += f", {metrics['bad_frames']} bad frames skipped"
    gyro = metrics.get("gyro_calibration") or {}
    if gyro.get("bias_applied") or gyro.get("rotation_applied"):
        bias = gyro["bias_deg_s"] if gyro["bias_applied"] else 0.0
        turn = gyro["rotation_deg"] if gyro["rotation_applied"] else 0.0
        line += f", gyro recalibrated (bias {bias:.2f} deg/s, camera-IMU rotation {turn:.1f} deg)"
    if "ate_rmse_m" in metrics:
        line += f", ATE {100 * metrics['ate_rmse_m']:.1f} cm, end drift {100 * metrics['end_drift_m']:.1f} cm"
    if "continued" in metrics:
        c = metrics["continued"]
        line += (f"; continued {c['map']} ({c['saved_keyframes']} keyframes) from frame {c['first_localized_frame']},"
                 f" {c['cross_session_loops']} loops between the sessions")
    return line


def _map_and_write(capture: Path, out: Path, cfg: Any, *, rate: float | None, mesh_format: str | None,
                   use_imu: bool, depth_topic: str | None, show_progress: bool,
                   on_bad_frame: Any = "skip", plot: bool = False,
                   mcap: tuple[Path | None, str] = (None, "foxglove"),
                   continued: tuple[Any, Path, int] | None = None) -> dict[str, Any]:  # fmt: skip
    """Read the capture, map it with a progress bar (or, ``continued`` = (the saved map, its folder, frames to
    localize within), localize it there and map on), write the run folder (and the MCAP file ``mcap`` names, with
    its encoding); the metrics written."""
    from lidarslam.cli.logs import read_capture_or_name_inside
    from lidarslam.depth3d.pipeline import run_capture
    from lidarslam.geometry.trajectory import Trajectory
    from lidarslam.runs.map3d import write_map3d_run

    with progress_bar("map3d", "frames", enabled=show_progress) as bar:
        reading = bar.add_task(f"reading {capture.name}", total=None, rate=0.0)
        if depth_topic is not None:
            from lidarslam.io.rosbag.depth import read_depth_rosbag

            cap = read_depth_rosbag(capture, depth_topic=depth_topic).subsampled(rate)
        else:
            cap = read_capture_or_name_inside(capture).subsampled(rate)
        bar.remove_task(reading)
        task = bar.add_task(capture.name, total=len(cap.frames), rate=0.0)
        start = time.perf_counter()

        def tick(done: int, total: int) -> None:
            if done % 5 == 0 or done == total:
                bar.update(task, completed=done, rate=done / max(time.perf_counter() - start, 1e-9))

        def warn(message: str) -> None:
            typer.echo(f"warning: {message}", err=True)

        if continued is None:
            result = run_capture(cap, cfg, use_imu=use_imu, on_frame=tick, on_bad_frame=on_bad_frame, warn=warn)
            reference = cap.reference if isinstance(cap.reference, Trajectory) else None
        else:  # the saved keyframes have no poses in this capture's reference: no reference map
            result, continued_metrics = _continue(cap, continued, cfg, bar, use_imu=use_imu, on_frame=tick,
                                                  on_bad_frame=on_bad_frame, warn=warn)  # fmt: skip
            reference = None
        bar.remove_task(task)
        bar.add_task("writing the run folder", total=None, rate=0.0)
        map_points, reference_map, metrics = _maps_and_metrics(result, cap, reference)
        if continued is not None:
            metrics["continued"] = continued_metrics
        tri = write_map3d_run(out, result.mapper, cap, metrics, cfg, map_points=map_points,
                              reference_map=reference_map, mesh_format=mesh_format, plot=plot)
        if mcap[0] is not None:
            write_map3d_mcap(mcap[0], result.mapper, map_points, mcap[1], mesh=tri)
    return metrics


def _maps_and_metrics(result: Any, cap: Any, reference: Any) -> tuple[Any, Any, dict[str, Any]]:
    """The map, the same keyframes' map at the reference's poses (None without them) and the run's metrics, as
    :func:`lidarslam.experiments.depth_run.reference_maps` and ``evaluate_run`` give them one after the other; the
    map at the reference and its crispness are made on a second thread while this one scores the run (scipy's
    KD-trees and numpy's sorts let go of the GIL): stray-office-a 12.5 s of CPU either way, 41-48 -> 36-38 s wall
    under a load of 5-7 on 2 cores. metrics.json's keys keep their order (the crispness of the map at the
    reference comes last, as ``evaluate_run`` puts it)."""
    from concurrent.futures import ThreadPoolExecutor

    from lidarslam.experiments.depth_run import evaluate_run, reference_keyframe_poses

    mapper = result.mapper
    poses = None
    if mapper.config.mode != "seed" and mapper.keyframes and reference is not None:
        poses = reference_keyframe_poses(mapper, reference)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="map3d-reference") as pool:
        at_reference = pool.submit(_reference_map, mapper, poses) if poses is not None else None
        map_points = mapper.map_points()
        metrics = evaluate_run(result, cap, maps=(map_points, None))
        reference_map, crispness = at_reference.result() if at_reference is not None else (None, {})
    metrics.update(crispness)
    return map_points, reference_map, metrics


def _reference_map(mapper: Any, poses: Any) -> tuple[Any, dict[str, Any]]:
    """The keyframes' map at ``poses`` (K, 4, 4) and metrics.json's ``crispness_reference`` (or its error)."""
    from lidarslam.experiments.depth_run import crispness_metrics

    reference_map = mapper.map_points(keyframe_poses=poses)
    crispness = crispness_metrics(reference_map, None)  # keyed as the estimate's map: renamed
    return reference_map, {key.replace("crispness", "crispness_reference", 1): v for key, v in crispness.items()}


def _continue(cap: Any, continued: tuple[Any, Path, int], cfg: Any, bar: Any, **run: Any) -> tuple[Any, dict[str, Any]]:
    """Localize ``cap`` in the saved map within its first frames, then map it on from there (``run``: the keywords
    of :func:`continue_capture`); (the run, metrics.json's ``continued``)."""
    import open3d as o3d

    from lidarslam.depth3d.continuation import continue_capture, localize_start, relocalization_map

    saved, folder, within = continued
    t = time.perf_counter()
    localizing = bar.add_task(f"localizing in {folder.name}", total=None, rate=0.0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):  # RANSAC's warnings off stdout
        start = localize_start(relocalization_map(saved), cap, cfg.preprocess, within=within)
    bar.remove_task(localizing)
    localize_s = time.perf_counter() - t
    result = continue_capture(saved, cap, start, cfg, **run)
    n = len(saved.keyframes)
    # the new edges after the first (which joins the session's first keyframe to the map it was localized in)
    cross = sum(e.loop and e.i < n <= e.j for e in result.mapper.edges[len(saved.edges) + 1:])
    return result, {
        "map": str(folder), "saved_keyframes": n, "saved_sessions": saved.sessions, "session": result.mapper.session,
        "first_localized_frame": start.frame, "localized_score": start.score, "localize_s": round(localize_s, 3),
        "not_localized": list(start.not_localized), "cross_session_loops": int(cross),
        "keyframes": len(result.mapper.keyframes), "pose_frame": "the saved map's (its first camera)",
    }  # fmt: skip
