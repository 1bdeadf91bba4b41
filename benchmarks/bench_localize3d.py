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


def build_maps(run: Path | None, clouds: list[np.ndarray]) -> dict[str, MapEntry]:
    """{map name: (points, viewpoints, [(alignment, T_map_world)], map ATE m)} for ours and the reference's;
    ``clouds``: the localized capture's frames at their true poses (world frame), for our map's local alignment."""
    if run is not None:
        est, ref = read_tum(run / "trajectory.tum"), read_tum(run / "reference.tum")
        own, at_ref = read_ply(run / "map.ply").points, read_ply(run / "map_reference.ply").points
    else:
        from lidarslam.depth3d.pipeline import reference_maps, run_capture

        capture = read_sevenscenes(DATA / "7scenes-200")
        result = run_capture(capture, MapperConfig(), use_imu=False)
        est, ref = result.mapper.trajectory(), capture.reference
        own, reference_map = reference_maps(result.mapper, ref)
        assert reference_map is not None
        at_ref = reference_map
    R, t, _ = umeyama(ref.poses[:, :3, 3], est.poses[:, :3, 3])
    T_map_world = se3_matrix(R, t)
    aligned = ref.poses[:, :3, 3] @ R.T + t
    ate_m = float(np.sqrt(np.mean(np.sum((aligned - est.poses[:, :3, 3]) ** 2, axis=1))))
    return {
        "ours": (own, est.poses[:, :3, 3], [("global", T_map_world),
                                            ("local", local_alignment(own, T_map_world, clouds))], ate_m),
        "reference": (at_ref, ref.poses[:, :3, 3], [("—", np.eye(4))], 0.0),
    }  # fmt: skip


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


def fmt(value: Any, digits: int = 1) -> str:
    return "—" if value is None or (isinstance(value, float) and not np.isfinite(value)) else f"{value:.{digits}f}"


def render(rows: list[dict[str, Any]], command: str) -> str:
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
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, help="a `lidarslam map3d` run folder of 7scenes-200 (else mapped here)")
    ap.add_argument("--maps", default="ours,reference", help="comma-separated: ours, reference")
    ap.add_argument("--modes", default="sequence,middle,from scratch", help="comma-separated")
    ap.add_argument("--write-docs", action="store_true", help="replace '## 3D relocalization' in docs/BENCHMARKS.md")
    args = ap.parse_args()
    if not (DATA / "7scenes-50").is_dir() or not (DATA / "7scenes-200").is_dir():
        print(f"{DATA}: 7scenes-50 or 7scenes-200 missing, nothing to do")
        return
    capture = read_sevenscenes(DATA / "7scenes-50")
    pre, rays = PreprocessConfig(), {}  # type: ignore[var-annotated]
    frames = list(capture.frames)
    points = [frame_points(f, pre, frame_stride(f, pre), rays) for f in frames]
    world = [f.T_world_camera for f in frames if f.T_world_camera is not None]
    maps = build_maps(args.run, [transform_points_3d(T, p) for T, p in list(zip(world, points, strict=True))[::5]])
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
    (ROOT / "benchmarks" / "results").mkdir(exist_ok=True)
    (ROOT / "benchmarks" / "results" / "localize3d.json").write_text(json.dumps(rows, indent=1) + "\n")
    command = "python benchmarks/bench_localize3d.py " + " ".join(sys.argv[1:])
    if args.write_docs:
        replace_section(DOC, "## 3D relocalization", render(rows, command))
    else:
        print(render(rows, command))


if __name__ == "__main__":
    main()
