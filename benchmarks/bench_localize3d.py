"""Relocalization of depth frames in a saved 3D map (issue 18, item 4): 7scenes-50 localized in 7scenes-200's map.

    .venv/bin/python benchmarks/bench_localize3d.py --write-docs          # rewrites '## 3D relocalization'
    .venv/bin/python benchmarks/bench_localize3d.py --run /tmp/map200     # a `lidarslam map3d` run folder, prints

The map is the 3D mapper's (default config, no IMU: 7-Scenes has none) from 7scenes-200 (every 5th frame of
the first 1000 of one 7-Scenes sequence), or the run folder ``--run`` names. 7scenes-50 is 50 consecutive frames
of another sequence of the same scene (its files differ), ground truth in the same world frame. Every frame is
localized without an initial pose by :class:`lidarslam.depth3d.relocalize.Relocalizer`, in three ways: the
sequence from its first frame; from its middle (frames 25..49); and every frame from scratch (a fresh
Relocalizer per frame: the global step alone).

Two maps: *ours*, the mapper's map.ply, in the mapper's frame (its first camera): the truth is brought into it
by the SE(3) alignment of the run's trajectory onto the 7-Scenes ground truth (all 200 frames, as ATE does),
so the errors include the map's own; and *reference*, the same keyframes at the ground truth's poses
(map_reference.ply, the capture's world frame): the localizer's error alone. A localization is false beyond
10 cm or 5 deg of the truth. Times are wall-clock per frame on this shared 2-core machine.

Multi-session (``--sessions``, on by default): 7scenes-50 continues the saved map of 7scenes-200 (its map3d.npz,
``lidarslam map3d CAPTURE --continue DIR``: :mod:`lidarslam.depth3d.continuation`): localized by the global step
within its first frames, then mapped on with the saved keyframes and graph. Its trajectory is scored against the
ground truth SE(3)-aligned by the whole continued run (ATE), and in the map's frame as the rows above (the truth
brought in by the mapping run's global or local alignment); beside it the combined map's crispness against the
saved map's, and how far the saved keyframes moved.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from docsections import replace_section  # noqa: E402
from lidarslam.depth3d.config import MapperConfig, PreprocessConfig  # noqa: E402
from lidarslam.depth3d.mapfile import SavedMap3D, load_map3d  # noqa: E402
from lidarslam.depth3d.preprocess import frame_points, frame_stride  # noqa: E402
from lidarslam.depth3d.relocalize import RelocalizationMap, Relocalizer  # noqa: E402
from lidarslam.geometry.align import umeyama  # noqa: E402
from lidarslam.geometry.se3 import se3_inverse, se3_matrix, transform_points_3d  # noqa: E402
from lidarslam.io.pointcloud import read_ply  # noqa: E402
from lidarslam.io.sevenscenes import read_sevenscenes  # noqa: E402
from lidarslam.io.tum import read_tum  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "depth"
DOC = ROOT / "docs" / "BENCHMARKS.md"
FALSE_M, FALSE_DEG = 0.10, 5.0


MapEntry = tuple[np.ndarray, np.ndarray, list[tuple[str, np.ndarray]], float]


def build_maps(run: Path | None, clouds: list[np.ndarray]) -> tuple[dict[str, MapEntry], SavedMap3D | None]:
    """({map name: (points, viewpoints, [(alignment, T_map_world)], map ATE m)} for ours and the reference's, our
    saved map (None: a ``--run`` folder without map3d.npz)); ``clouds``: the localized capture's frames at their
    true poses (world frame), for our map's local alignment."""
    if run is not None:
        est, ref = read_tum(run / "trajectory.tum"), read_tum(run / "reference.tum")
        own, at_ref = read_ply(run / "map.ply").points, read_ply(run / "map_reference.ply").points
        saved = load_map3d(run) if (run / "map3d.npz").is_file() else None
    else:
        from lidarslam.depth3d.pipeline import run_capture
        from lidarslam.experiments.depth_run import reference_maps

        capture = read_sevenscenes(DATA / "7scenes-200")
        result = run_capture(capture, MapperConfig(), use_imu=False)
        est, ref = result.mapper.trajectory(), capture.reference
        own, reference_map = reference_maps(result.mapper, ref)
        assert reference_map is not None
        at_ref = reference_map
        saved = result.mapper.saved_map()
    R, t, _ = umeyama(ref.poses[:, :3, 3], est.poses[:, :3, 3])
    T_map_world = se3_matrix(R, t)
    aligned = ref.poses[:, :3, 3] @ R.T + t
    ate_m = float(np.sqrt(np.mean(np.sum((aligned - est.poses[:, :3, 3]) ** 2, axis=1))))
    return {
        "ours": (own, est.poses[:, :3, 3], [("global", T_map_world),
                                            ("local", local_alignment(own, T_map_world, clouds))], ate_m),
        "reference": (at_ref, ref.poses[:, :3, 3], [("—", np.eye(4))], 0.0),
    }, saved  # fmt: skip


def local_alignment(map_points: np.ndarray, T_map_world: np.ndarray, clouds: list[np.ndarray]) -> np.ndarray:
    """T_map_world where the capture goes: the capture's frames at their true poses (world frame, one cloud)
    registered point-to-plane onto the map from ``T_map_world`` (the map's own offset there, its drift elsewhere
    aside)."""
    import open3d as o3d

    from lidarslam.depth3d.cloud import voxel_downsample

    reg = o3d.pipelines.registration
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(map_points))
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(voxel_downsample(np.vstack(clouds), 0.025)))
    T = T_map_world
    for distance in (0.15, 0.05, 0.03):
        T = reg.registration_icp(source, target, distance, T, reg.TransformationEstimationPointToPlane(),
                                 reg.ICPConvergenceCriteria(max_iteration=50)).transformation  # fmt: skip
    return np.asarray(T, dtype=np.float64)


def localize_all(relocalization_map: RelocalizationMap, points: list[np.ndarray], order: list[int], *,
                 fresh: bool) -> list[dict[str, Any]]:  # fmt: skip
    """One row per frame of ``order``: status, pose (None when not localized), seconds."""
    rows = []
    localizer = Relocalizer(relocalization_map)
    for k in order:
        if fresh:
            localizer = Relocalizer(relocalization_map)
        t = time.perf_counter()
        res = localizer.localize(points[k])
        row: dict[str, Any] = {"frame": k, "status": res.status, "seconds": time.perf_counter() - t,
                               "reason": res.reason, "score": res.score, "rival": res.rival_score,
                               "pose": res.pose}  # fmt: skip
        rows.append(row)
    return rows


def with_errors(rows: list[dict[str, Any]], truth: list[np.ndarray]) -> list[dict[str, Any]]:
    """The rows with the errors of their poses against ``truth`` (map frame): error_m, error_deg."""
    out = []
    for row in rows:
        row = {k: v for k, v in row.items() if k != "pose"} | {"pose": row["pose"]}
        if row["pose"] is not None:
            d = se3_inverse(truth[row["frame"]]) @ row["pose"]
            row["error_m"] = float(np.linalg.norm(d[:3, 3]))
            row["error_deg"] = float(np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude()))
        out.append(row)
    return out


def summarize(name: str, alignment: str, mode: str, rows: list[dict[str, Any]], ate_m: float) -> dict[str, Any]:
    done = [r for r in rows if "error_m" in r]
    false = [r for r in done if r["error_m"] > FALSE_M or r["error_deg"] > FALSE_DEG]
    pos = np.array([100 * r["error_m"] for r in done]) if done else np.array([np.nan])
    rot = np.array([r["error_deg"] for r in done]) if done else np.array([np.nan])
    times = {s: [1000 * r["seconds"] for r in rows if r["status"] == s] for s in ("global", "tracked")}
    reasons: dict[str, int] = {}
    for r in rows:
        if r["status"] == "not localized":
            key = r["reason"].split(":")[0].split(" (")[0]
            reasons[key] = reasons.get(key, 0) + 1
    return {
        "map": name, "alignment": alignment, "mode": mode, "map_ate_cm": 100 * ate_m, "frames": len(rows),
        "localized": len(done),
        "global": sum(r["status"] == "global" for r in rows), "tracked": sum(r["status"] == "tracked" for r in rows),
        "lost": sum(r["status"] == "lost" for r in rows), "not_localized": sum(r["status"] == "not localized"
                                                                              for r in rows),
        "first_localized": next((i for i, r in enumerate(rows) if "error_m" in r), None), "false": len(false),
        "pos_median_cm": float(np.median(pos)), "pos_p90_cm": float(np.percentile(pos, 90)),
        "pos_max_cm": float(np.max(pos)), "rot_median_deg": float(np.median(rot)), "rot_max_deg": float(np.max(rot)),
        "global_ms": float(np.median(times["global"])) if times["global"] else None,
        "tracked_ms": float(np.median(times["tracked"])) if times["tracked"] else None,
        "not_localized_reasons": reasons,
        "rival_max": max((r["rival"] for r in rows if "error_m" in r), default=0.0),
        "score_min": min((r["score"] for r in rows if "error_m" in r), default=0.0),
    }  # fmt: skip


def continue_session(saved: SavedMap3D, alignments: list[tuple[str, np.ndarray]],
                     ate_map_m: float) -> list[dict[str, Any]]:  # fmt: skip
    """7scenes-50 continuing the saved map (localized, then mapped on): one row per alignment of the truth into the
    map's frame, each with the ATE of the whole continued run, the crispness before and after, the time."""
    import open3d as o3d

    from lidarslam.depth3d.continuation import continue_capture, localize_start, relocalization_map
    from lidarslam.depth3d.keyframes import global_map
    from lidarslam.depth3d.pipeline import run_capture
    from lidarslam.eval.crispness import map_crispness
    from lidarslam.eval.trajectory import ate
    from lidarslam.experiments.depth_run import poses_at

    capture = read_sevenscenes(DATA / "7scenes-50")
    t0 = time.perf_counter()
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        start = localize_start(relocalization_map(saved), capture, saved.mapper_config().preprocess)
    t1 = time.perf_counter()
    result = continue_capture(saved, capture, start, use_imu=False)
    t2 = time.perf_counter()
    alone = ate(run_capture(capture, MapperConfig(), use_imu=False).mapper.trajectory(), capture.reference)
    mapper, est = result.mapper, result.mapper.trajectory()
    n = len(saved.keyframes)
    before = map_crispness(global_map(list(saved.keyframes), saved.keyframe_poses(), saved.mapper_config().map))
    after = map_crispness(mapper.map_points())
    moved = np.linalg.norm(np.stack([kf.T_world_camera[:3, 3] for kf in mapper.keyframes[:n]])
                           - saved.keyframe_poses()[:, :3, 3], axis=1)  # fmt: skip
    truth_world = poses_at(capture.reference, est.stamps)
    se3 = ate(est, capture.reference, alignment="se3")
    rows = []
    for alignment, T_map_world in alignments:
        per_frame = [{"frame": start.frame + k, "status": "continued", "seconds": 0.0, "reason": "", "score": 1.0,
                      "rival": 0.0, "pose": T} for k, T in enumerate(est.poses)]  # fmt: skip
        truth = {start.frame + k: T_map_world @ T for k, T in enumerate(truth_world) if T is not None}
        errors = with_errors([r for r in per_frame if r["frame"] in truth], [truth.get(k, np.eye(4))
                                                                             for k in range(len(capture.frames))])
        done = [r for r in errors if "error_m" in r]
        pos = np.array([100 * r["error_m"] for r in done])
        rows.append({
            "map": "ours", "alignment": alignment, "map_ate_cm": 100 * ate_map_m, "frames": len(capture.frames),
            "first_localized": start.frame, "localized": len(est), "lost": mapper.stats().lost_frames,
            "false": sum(r["error_m"] > FALSE_M or r["error_deg"] > FALSE_DEG for r in done),
            "ate_se3_cm": 100 * se3.rmse_m, "alone_ate_cm": 100 * alone.rmse_m, "pos_median_cm": float(np.median(pos)),
            "pos_p90_cm": float(np.percentile(pos, 90)), "pos_max_cm": float(np.max(pos)),
            "rot_median_deg": float(np.median([r["error_deg"] for r in done])),
            "saved_keyframes": n, "new_keyframes": len(mapper.keyframes) - n,
            "loops_between": sum(e.loop and e.i < n <= e.j for e in mapper.edges[len(saved.edges) + 1:]),
            "loops": mapper.stats().loop_closures, "moved_median_cm": float(100 * np.median(moved)),
            "moved_max_cm": float(100 * np.max(moved)), "spread_before_cm": before.spread_p50_cm,
            "spread_after_cm": after.spread_p50_cm, "thickness_before_cm": before.thickness_p50_cm,
            "thickness_after_cm": after.thickness_p50_cm, "map_points_before": before.points,
            "map_points_after": after.points, "localize_s": t1 - t0, "map_s": t2 - t1,
        })  # fmt: skip
    return rows


def render_sessions(rows: list[dict[str, Any]]) -> list[str]:
    """The multi-session table (empty without rows)."""
    if not rows:
        return []
    r0 = rows[0]
    lines = [
        "",
        "### Multi-session: 7scenes-50 continuing the map of 7scenes-200",
        "",
        "`lidarslam map3d CAPTURE --continue DIR --out OUT` (`lidarslam.depth3d.continuation`): 7scenes-50",
        "localized in the saved map (map3d.npz) by the global step above within its first frames, then mapped on by",
        "the 3D mapper with the saved keyframes and pose graph in its graph (loops close between the sessions, the",
        "final refinement runs over both): one map, the new trajectory in the saved map's frame. *ATE*: the",
        "continued trajectory against the ground truth SE(3)-aligned by the whole run (7scenes-50 mapped alone,",
        f"in its own frame: {fmt(r0['alone_ate_cm'], 2)} cm); *in the map's frame*: against the truth brought into",
        "the map's frame as above (*global*: by the mapping run's alignment, so the map's own error is in it;",
        "*local*: where the capture goes), no alignment of the continued run (compare the localization-only rows",
        "above). Crispness (spread / thickness p50, `lidarslam.eval.crispness`) of the saved map, then of the",
        "combined one.",
        "",
        "| truth aligned | frames | localized (first at) | lost | false | ATE SE(3) cm | in the map's frame:"
        " position median / p90 / max cm | rotation median deg | keyframes saved + new | loops between the"
        " sessions (all loops) | saved keyframes moved median / max cm | map spread p50 cm, saved -> combined"
        " | thickness p50 cm | map points | localize s | map s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['alignment']} | {r['frames']} | {r['localized']} ({r['first_localized']}) | {r['lost']} |"
            f" {r['false']} | {fmt(r['ate_se3_cm'], 2)} | {fmt(r['pos_median_cm'], 2)} / {fmt(r['pos_p90_cm'], 2)}"
            f" / {fmt(r['pos_max_cm'], 2)} | {fmt(r['rot_median_deg'], 2)} | {r['saved_keyframes']} +"
            f" {r['new_keyframes']} | {r['loops_between']} ({r['loops']}) | {fmt(r['moved_median_cm'], 2)} /"
            f" {fmt(r['moved_max_cm'], 2)} | {fmt(r['spread_before_cm'], 2)} -> {fmt(r['spread_after_cm'], 2)} |"
            f" {fmt(r['thickness_before_cm'], 2)} -> {fmt(r['thickness_after_cm'], 2)} |"
            f" {int(r['map_points_before'])} -> {int(r['map_points_after'])} | {fmt(r['localize_s'])} |"
            f" {fmt(r['map_s'])} |"
        )
    lines += ["", f"The map's own ATE (7scenes-200): {fmt(r0['map_ate_cm'])} cm. Times wall-clock on the shared"
              " machine; *map s* covers the continued mapping of the frames and the final refinement of all"
              " keyframes."]  # fmt: skip
    return lines


def fmt(value: Any, digits: int = 1) -> str:
    return "—" if value is None or (isinstance(value, float) and not np.isfinite(value)) else f"{value:.{digits}f}"


def render(rows: list[dict[str, Any]], command: str, sessions: list[dict[str, Any]] | None = None) -> str:
    lines = [
        "Issue 18, item 4: the frames of 7scenes-50 (another sequence of the same 7-Scenes scene, 30 Hz) localized",
        "without an initial pose in the map of the 3D mapper on 7scenes-200 (default config), by",
        "`lidarslam.depth3d.relocalize.Relocalizer` (`lidarslam map3d CAPTURE --map DIR --out OUT`): FPFH + RANSAC",
        "(Open3D) against the whole map, point-to-plane ICP (small_gicp), accepted when >= 60 % of the frame's points",
        "lie within 3 cm of the map at <= 2 cm RMSE, no direction is weakly constrained and the best rival (RANSAC",
        "again with the map around the pose taken out, refined) fits < 75 % as well; then tracked by ICP from the",
        "last pose. *ours*: the mapper's map.ply, in its own frame; the truth brought into it by the SE(3) alignment",
        "of the mapping run's trajectory onto the ground truth (*global*, all 200 frames: the map's ATE in the column)",
        "or by registering 7scenes-50's frames at their true poses (every 5th, one cloud) onto the map from there",
        "(*local*: the map's own offset where the capture goes, its drift elsewhere aside). *reference*: the same",
        "keyframes at the ground truth's poses (map_reference.ply): the localizer's error alone. False: > 10 cm or",
        "5 deg from the truth. Errors over the localized frames; times wall-clock, median per frame, on this shared",
        "2-core machine (Open3D's RANSAC may use both cores). *first at*: the first localized frame, counted from",
        "the start; *best rival's inliers*: the highest inlier share of a rival hypothesis elsewhere among the frames",
        f"found by the global step (the localized frames' own: {min(r['score_min'] for r in rows):.2f} and above; a",
        "rival at 75 % of the pose's share makes the frame not localized).",
        "",
        f"`{command}`",
        "",
        "| map | truth aligned | map ATE cm | start | frames | localized (global + tracked) | first at"
        " | not localized | lost | false | position median / p90 / max cm | rotation median / max deg"
        " | best rival's inliers | global ms | tracked ms |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        first = "—" if r["first_localized"] is None else str(r["first_localized"])
        lines.append(
            f"| {r['map']} | {r['alignment']} | {fmt(r['map_ate_cm'])} | {r['mode']} | {r['frames']} |"
            f" {r['localized']} ({r['global']} + {r['tracked']}) | {first} |"
            f" {r['not_localized']} | {r['lost']} | {r['false']} | {fmt(r['pos_median_cm'], 2)} /"
            f" {fmt(r['pos_p90_cm'], 2)} / {fmt(r['pos_max_cm'], 2)} | {fmt(r['rot_median_deg'], 2)} /"
            f" {fmt(r['rot_max_deg'], 2)} | {fmt(r['rival_max'], 2)} | {fmt(r['global_ms'], 0)} |"
            f" {fmt(r['tracked_ms'], 0)} |"
        )
    reasons = [f"{r['map']} / {r['mode']}: " + ", ".join(f"{k} {v}" for k, v in r["not_localized_reasons"].items())
               for r in rows if r["not_localized_reasons"] and r["alignment"] != "local"]  # fmt: skip
    if reasons:
        lines += ["", "Why frames were not localized: " + "; ".join(reasons) + "."]
    lines += render_sessions(sessions or [])
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, help="a `lidarslam map3d` run folder of 7scenes-200 (else mapped here)")
    ap.add_argument("--maps", default="ours,reference", help="comma-separated: ours, reference")
    ap.add_argument("--modes", default="sequence,middle,from scratch", help="comma-separated")
    ap.add_argument("--write-docs", action="store_true", help="replace '## 3D relocalization' in docs/BENCHMARKS.md")
    ap.add_argument("--no-sessions", action="store_true", help="leave out the multi-session row")
    args = ap.parse_args()
    if not (DATA / "7scenes-50").is_dir() or not (DATA / "7scenes-200").is_dir():
        print(f"{DATA}: 7scenes-50 or 7scenes-200 missing, nothing to do")
        return
    capture = read_sevenscenes(DATA / "7scenes-50")
    pre, rays = PreprocessConfig(), {}  # type: ignore[var-annotated]
    frames = list(capture.frames)
    points = [frame_points(f, pre, frame_stride(f, pre), rays) for f in frames]
    world = [f.T_world_camera for f in frames if f.T_world_camera is not None]
    maps, saved = build_maps(args.run, [transform_points_3d(T, p)
                                        for T, p in list(zip(world, points, strict=True))[::5]])  # fmt: skip
    orders = {"sequence": list(range(50)), "middle": list(range(25, 50)), "from scratch": list(range(50))}
    rows = []
    for name in args.maps.split(","):
        map_points, views, alignments, ate_m = maps[name]
        relocalization_map = RelocalizationMap(map_points, viewpoints=views)
        for mode in args.modes.split(","):
            per_frame = localize_all(relocalization_map, points, orders[mode], fresh=mode == "from scratch")
            for alignment, T_map_world in alignments:
                row = summarize(name, alignment, mode, with_errors(per_frame, [T_map_world @ T for T in world]), ate_m)
                rows.append(row)
                print(json.dumps(row), flush=True)
    sessions: list[dict[str, Any]] = []
    if not args.no_sessions and saved is not None:
        sessions = continue_session(saved, maps["ours"][2], maps["ours"][3])
        for row in sessions:
            print(json.dumps(row), flush=True)
    (ROOT / "benchmarks" / "results").mkdir(exist_ok=True)
    (ROOT / "benchmarks" / "results" / "localize3d.json").write_text(json.dumps(rows, indent=1) + "\n")
    if sessions:
        (ROOT / "benchmarks" / "results" / "continue3d.json").write_text(json.dumps(sessions, indent=1) + "\n")
    command = "python benchmarks/bench_localize3d.py " + " ".join(sys.argv[1:])
    if args.write_docs:
        replace_section(DOC, "## 3D relocalization", render(rows, command, sessions))
    else:
        print(render(rows, command, sessions))


if __name__ == "__main__":
    main()
