"""3D depth mapping on the real captures: our mapper's back ends, the seed replica and peers, one run.

    .venv/bin/python benchmarks/bench_depth3d.py [--quick] [--out benchmarks/results/depth3d.json]

Captures (../shared/data/depth/): stray-office-a at its own 60 Hz and at 10 Hz (the seed's upload
interval), 7scenes-50 (Kinect 640x480, subsampled to 320x240 by the mapper's stride), arkit-raw-object,
7scenes-200 (every 5th Kinect frame, ground truth) and 3dscanner-corridor (3D Scanner App, 5 Hz, 68 m).
Methods: ``ours`` (default config: small_gicp GICP frame-to-local-map, gyro prior, loop closure), our mapper
with the other back ends, ``seed`` (the replica: Open3D point-to-point against the global map, SOR,
downsampling), and peers used as their authors ship them: KISS-ICP's python pipeline on the camera points,
small_gicp GICP frame-to-frame. Scores against the capture's own poses (ARKit / 7-Scenes ground truth):
ATE RMSE after SE(3) alignment, end drift, ms/frame (mapping only, frames preloaded), seed cloud metrics.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from docsections import replace_section
from lidarslam.depth3d.config import MapperConfig, for_backend
from lidarslam.depth3d.pipeline import RunResult, run_capture
from lidarslam.eval.trajectory import ate, end_drift_m
from lidarslam.experiments.depth_run import consecutive_metrics
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io.depth_registry import read_capture
from lidarslam.types.depth import Capture, LazyFrames

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "depth"
IMAGES = Path(__file__).resolve().parents[1] / "docs" / "img" / "depth3d"


def slug(label: str) -> str:
    """'stray-office-a @60 Hz' -> 'stray-office-a-60hz': a capture label as a file name."""
    keep = "".join(ch if ch.isalnum() or ch == "-" else " " for ch in label.split("(")[0].lower())
    return "-".join(keep.split()).replace("-hz", "hz")


def draw_maps(path: Path, label: str, method: str, result: RunResult, capture: Capture,
              maps: tuple[np.ndarray, np.ndarray | None]) -> str:
    """One PNG: the top view of our map (our path, the reference's aligned onto it) beside the same keyframes'
    map at the reference's poses; returns the path relative to docs/."""
    import tempfile

    from PIL import Image

    from lidarslam.viz.map3d_plots import plot_map3d_top

    own, at_reference = maps
    traj = result.mapper.trajectory()
    with tempfile.TemporaryDirectory() as tmp:
        left, right = Path(tmp) / "own.png", Path(tmp) / "ref.png"
        plot_map3d_top(left, own, traj, reference=capture.reference, title=f"{label}, {method}: our map and path")
        panels = [Image.open(left)]
        if at_reference is not None and capture.reference is not None:
            plot_map3d_top(right, at_reference, capture.reference,
                           title=f"{label}: the same keyframes at the reference's poses")
            panels.append(Image.open(right))
        out = Image.new("RGB", (sum(im.width for im in panels), max(im.height for im in panels)), "white")
        x = 0
        for im in panels:
            out.paste(im.convert("RGB"), (x, 0))
            x += im.width
        path.parent.mkdir(parents=True, exist_ok=True)
        out.save(path, optimize=True)
    return str(path.relative_to(path.parents[2]))


def preload(capture: Capture) -> Capture:
    frames = list(capture.frames)
    return Capture(capture.name, LazyFrames(len(frames), frames.__getitem__), capture.reference, capture.imu,
                   capture.format, capture.notes)


def peer_points(frame: Any, stride: int) -> np.ndarray:
    return frame.points(min_confidence=1, min_depth_m=0.1, max_depth_m=4.0, stride=stride)


def run_kiss_icp(capture: Capture) -> tuple[Trajectory, float, float]:
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    cfg = KISSConfig()
    cfg.data.max_range = 4.0
    cfg.data.min_range = 0.1
    cfg.data.deskew = False
    cfg.mapping.voxel_size = 0.05
    cfg.registration.max_num_threads = 1
    odo = KissICP(cfg)
    stride = max(1, round(capture.frames[0].shape[1] / 256))
    poses, elapsed, cpu = [], 0.0, 0.0
    for f in capture.frames:
        pts = peer_points(f, stride)
        t0, c0 = time.perf_counter(), time.process_time()
        odo.register_frame(pts, np.zeros(len(pts)))
        elapsed += time.perf_counter() - t0
        cpu += time.process_time() - c0
        poses.append(np.array(odo.last_pose))
    return Trajectory(np.array([f.stamp for f in capture.frames]), np.stack(poses)), elapsed, cpu


def run_small_gicp_f2f(capture: Capture) -> tuple[Trajectory, float, float]:
    import small_gicp

    stride = max(1, round(capture.frames[0].shape[1] / 256))
    T = np.eye(4)
    poses, elapsed, cpu, prev = [], 0.0, 0.0, None
    for f in capture.frames:
        pts = peer_points(f, stride)
        t0, c0 = time.perf_counter(), time.process_time()
        cur, tree = small_gicp.preprocess_points(pts, downsampling_resolution=0.05, num_neighbors=10)
        if prev is not None:
            res = small_gicp.align(prev[0], cur, prev[1], registration_type="GICP", max_correspondence_distance=0.1)
            T = T @ np.array(res.T_target_source)
        prev = (cur, tree)
        elapsed += time.perf_counter() - t0
        cpu += time.process_time() - c0
        poses.append(T.copy())
    return Trajectory(np.array([f.stamp for f in capture.frames]), np.stack(poses)), elapsed, cpu


def score(name: str, capture: Capture, traj: Trajectory, elapsed: float, cpu: float, lost: int,
          clouds: dict[str, float] | None) -> dict[str, Any]:
    ref = capture.reference
    n = max(len(traj), 1)
    row: dict[str, Any] = {"method": name, "frames": len(traj), "ms_per_frame": 1000 * elapsed / n,
                           "cpu_ms_per_frame": 1000 * cpu / n, "lost_frames": lost}
    try:
        row["ate_rmse_cm"] = 100 * ate(traj, ref).rmse_m
        row["sim3_ate_cm"] = 100 * ate(traj, ref, alignment="sim3").rmse_m
        row["end_drift_cm"] = 100 * end_drift_m(traj, ref)
    except Exception as err:  # a diverged peer: report, don't stop the run
        row["error"] = str(err)
    if clouds:
        row["clouds"] = clouds
    return row


def bench_capture(label: str, capture: Capture, methods: list[str]) -> list[dict[str, Any]]:
    """Every method on one capture; ``ours`` also draws its map (docs/img/depth3d/<capture>.png)."""
    rows = []
    ref_clouds: dict[str, float] | None = None
    for method in methods:
        print(f"  {label}: {method} ...", file=sys.stderr, flush=True)
        if method in ("kiss-icp", "small-gicp-f2f"):
            traj, elapsed, cpu = (run_kiss_icp if method == "kiss-icp" else run_small_gicp_f2f)(capture)
            rows.append(score(method, capture, traj, elapsed, cpu, 0, None))
            continue
        no_imu = method == "ours-no-imu"  # a client that streams no inertial samples (the service's default)
        cfg = MapperConfig() if method in ("ours", "ours-no-imu") else for_backend(method.removeprefix("ours-"))
        result: RunResult = run_capture(capture, cfg, use_imu=not no_imu)
        traj = result.mapper.trajectory()
        clouds = consecutive_metrics(result, traj)
        if ref_clouds is None and capture.reference is not None:
            ref_clouds = consecutive_metrics(result, capture.reference)
            rows.append({"method": "reference poses (ARKit / ground truth)", "clouds": ref_clouds})
        st = result.mapper.stats()
        row = score(method, capture, traj, result.processing_s, result.cpu_s, st.lost_frames, clouds)
        if method in ("ours", "ours-no-imu"):  # the map's crispness beside the reference-posed map's
            from lidarslam.experiments.depth_run import crispness_metrics, reference_maps

            maps = reference_maps(result.mapper, capture.reference)
            row.update(crispness_metrics(*maps))
            if method == "ours":  # every benchmark shows each map as a picture
                row["map_image"] = draw_maps(IMAGES / f"{slug(label)}.png", label, method, result, capture, maps)
        row.update({"keyframes": st.keyframes, "loop_closures": st.loop_closures, "relocalized": st.relocalized_frames,
                    "cpu_ms_p99": float(np.percentile(result.frame_cpu_ms, 99)),
                    "cpu_ms_max": float(np.max(result.frame_cpu_ms))})
        rows.append(row)
    return rows


def phase_capture(capture: Capture, rate_hz: float, phase: int) -> Capture:
    """Every k-th frame from frame ``phase`` on (k as in Capture.subsampled): the same rate, other frames."""
    frames = capture.frames
    own = (len(frames) - 1) / max(frames[len(frames) - 1].stamp - frames[0].stamp, 1e-9)
    step = max(1, round(own / rate_hz))
    picked = list(range(phase % step, len(frames), step))
    ref = capture.reference
    return Capture(capture.name, LazyFrames(len(picked), lambda i: frames[picked[i]]),
                   type(ref)(ref.stamps[picked], ref.poses[picked]), capture.imu, capture.format, capture.notes)


def bench_phases(capture: Capture, rate_hz: float, phases: int, *, use_imu: bool = True) -> list[dict[str, Any]]:
    """``ours`` on each subsampling phase of a capture: how much one 10 Hz figure depends on which frames."""
    rows = []
    for phase in range(phases):
        print(f"  phase {phase}/{phases} @{rate_hz:g} Hz{'' if use_imu else ' without IMU'} ...", file=sys.stderr,
              flush=True)
        cap = preload(phase_capture(capture, rate_hz, phase))
        result = run_capture(cap, MapperConfig(), max_samples=1, use_imu=use_imu)
        st = result.mapper.stats()
        row = score(f"ours phase {phase}", cap, result.mapper.trajectory(), result.processing_s, result.cpu_s,
                    st.lost_frames, None)
        row.update({"phase": phase, "restarted": st.restarted_frames, "relocalized": st.relocalized_frames,
                    "prior_rescued": result.mapper.prior_rescued})
        rows.append(row)
    return rows


#: The gyro faults of ``--imu-faults``: (label, gyro bias deg/s, declared camera-IMU rotation off by deg, about an axis)
IMU_FAULTS: list[tuple[str, float, float, tuple[float, float, float]]] = [
    ("as recorded", 0.0, 0.0, (0.0, 0.0, 1.0)),
    ("gyro bias 1 deg/s", 1.0, 0.0, (0.0, 0.0, 1.0)),
    ("gyro bias 3 deg/s", 3.0, 0.0, (0.0, 0.0, 1.0)),
    ("rotation 10 deg off", 0.0, 10.0, (0.3, 1.0, -0.4)),
    ("rotation 90 deg off (oblique)", 0.0, 90.0, (0.3, 1.0, -0.4)),
    ("axes mixed up (90 deg about z)", 0.0, 90.0, (0.0, 0.0, 1.0)),
]


def faulty_imu(imu: Any, bias_deg_s: float, off_deg: float, axis: tuple[float, float, float]) -> Any:
    """``imu`` with a constant gyro bias (along a fixed oblique direction of the IMU's axes) and its declared
    camera-IMU rotation turned by ``off_deg`` about ``axis`` (in the camera's axes)."""
    from scipy.spatial.transform import Rotation

    from lidarslam.types.depth import ImuSamples

    d = np.array([0.6, -0.5, 0.62]) / np.linalg.norm([0.6, -0.5, 0.62])
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.radians(off_deg) * a).as_matrix() @ imu.R_camera_imu
    return ImuSamples(imu.stamps, imu.accel, imu.gyro + np.radians(bias_deg_s) * d, R, imu.accel_sign)


def bench_imu_faults(stray: Capture) -> list[dict[str, Any]]:
    """``ours`` on stray-office-a @60 Hz and @10 Hz (phase 0) with its imu.csv given each fault of
    :data:`IMU_FAULTS`, with the gyro's calibration (``motion.gyro_calibration``) and without it, beside no IMU."""
    import dataclasses

    off = MapperConfig()
    off = dataclasses.replace(off, motion=dataclasses.replace(
        off.motion, gyro_calibration=dataclasses.replace(off.motion.gyro_calibration, enabled=False)))
    rows = []
    for rate, cap in (("60 Hz", stray), ("10 Hz", phase_capture(stray, 10.0, 0))):
        frames = preload(cap)
        none = run_capture(frames, MapperConfig(), use_imu=False, max_samples=1)
        none_cm = 100 * ate(none.mapper.trajectory(), cap.reference).rmse_m
        for label, bias, rot, axis in IMU_FAULTS:
            print(f"  imu faults @{rate}: {label} ...", file=sys.stderr, flush=True)
            faulty = Capture(frames.name, frames.frames, frames.reference, faulty_imu(stray.imu, bias, rot, axis),
                             frames.format, frames.notes)
            row: dict[str, Any] = {"rate": rate, "fault": label, "no_imu_cm": none_cm}
            for key, cfg in (("calibrated", MapperConfig()), ("uncalibrated", off)):
                result = run_capture(faulty, cfg, max_samples=1)
                row[f"{key}_cm"] = 100 * ate(result.mapper.trajectory(), cap.reference).rmse_m
                fit = getattr(result.mapper, "gyro_calibrator", None)
                if key == "calibrated" and fit is not None and fit.fit is not None:
                    row["fit"] = fit.fit.as_dict()
            rows.append(row)
    return rows


def applied_parts(fit: dict[str, Any]) -> str:
    parts = [name for name in ("rotation", "bias") if fit.get(f"{name}_applied")]
    return " and ".join(parts) if parts else "neither"


def imu_faults_command(stray: Capture, out: Path, from_json: Path | None) -> int:
    """``--imu-faults``: run the faults (or read an earlier run's JSON) and print the table."""
    if from_json is not None:
        rows = json.loads(from_json.read_text())["imu_faults"]
    else:
        rows = bench_imu_faults(stray)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"imu_faults": rows, "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())},
                                  indent=2) + "\n")
    print("\n".join(render_imu_faults(rows)))
    return 0


def render_imu_faults(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["| rate | imu.csv | ATE cm, calibrated | uncalibrated | no IMU | fitted bias deg/s | fitted rotation deg "
             "| applied at the end |", "|---|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        f = r.get("fit") or {}
        lines.append(f"| {r['rate']} | {r['fault']} | {fmt(r['calibrated_cm'])} | {fmt(r['uncalibrated_cm'])} "
                     f"| {fmt(r['no_imu_cm'])} | {fmt(f.get('bias_deg_s'), 2)} | {fmt(f.get('rotation_deg'))} "
                     f"| {applied_parts(f)} |")
    return lines


def reference_check(label: str, capture: Capture) -> dict[str, Any]:
    """The depth against the capture's reference (:mod:`lidarslam.depth3d.consistency`), on the keyframes of a run
    without the IMU: how far the refinement started at the reference's poses moves from them, beside the keyframe
    ATE of that run's own refinement."""
    from lidarslam.depth3d.consistency import depth_reference_agreement
    from lidarslam.experiments.depth_run import reference_keyframe_poses

    print(f"  {label}: the depth against the reference ...", file=sys.stderr, flush=True)
    result = run_capture(capture, MapperConfig(), use_imu=False, max_samples=1)
    mapper = result.mapper
    ref = reference_keyframe_poses(mapper, capture.reference) if capture.reference is not None else None
    if ref is None or len(mapper.keyframes) < 3:
        return {"error": "no reference pose for every keyframe, or fewer than 3 keyframes"}
    stamps = np.array([kf.stamp for kf in mapper.keyframes])
    own = Trajectory(stamps, np.stack([kf.T_world_camera for kf in mapper.keyframes]))
    got = depth_reference_agreement(mapper.keyframes, ref, mapper._registration(), mapper.config.refine)
    return {**got.as_dict(), "own_keyframe_ate_m": ate(own, Trajectory(stamps, ref)).rmse_m,
            "own_ate_m": ate(mapper.trajectory(), capture.reference).rmse_m}


def render_reference_check(rows: dict[str, dict[str, Any]]) -> list[str]:
    import textwrap

    about = ("Each capture mapped without its IMU; its keyframes then put at the reference's poses and refined there "
             "(the final refinement's pair edges, graph and holds, `lidarslam.depth3d.consistency`), and consecutive "
             "keyframes registered from the reference's relative pose. \"from the reference\" = keyframe ATE of that "
             "refinement against the reference: no depth-only mapper is expected to end much closer to the reference "
             "than that; \"ours\" = the keyframe ATE of the run's own refinement. The consecutive pairs' moves are "
             "medians; \"along step\" = the median move along the reference's step over its length (+3 % = the "
             "depth's steps are 3 % longer; over the steps of at least 5 cm, — for fewer than 10).")
    lines = ["### The depth against the reference (generated: `bench_depth3d.py --reference-check`)", "",
             *textwrap.wrap(about, 115), "",
             "| capture | keyframes | ATE ours (all frames) cm | keyframes: ours cm | from the reference cm | Sim3 cm "
             "| consecutive pairs | move cm | move deg | along step % |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for label, r in rows.items():
        if "error" in r:
            lines.append(f"| {label} | {r['error']} |||||||||")
            continue
        lines.append(f"| {label} | {r['keyframes']:.0f} | {fmt(100 * r['own_ate_m'])} "
                     f"| {fmt(100 * r['own_keyframe_ate_m'])} "
                     f"| {fmt(100 * r['refined_ate_m'])} | {fmt(100 * r['refined_sim3_ate_m'])} "
                     f"| {r['consecutive_pairs']:.0f} | {fmt(100 * r['consecutive_translation_m'], 2)} "
                     f"| {fmt(r['consecutive_rotation_deg'], 2)} "
                     f"| {fmt(100 * r['along_step_excess']) if r.get('along_steps', 0) >= 10 else '—'} |")
    lines.append("")
    return lines


def fmt(value: Any, digits: int = 1) -> str:
    return f"{value:.{digits}f}" if isinstance(value, int | float) and np.isfinite(value) else "—"


def render(report: dict[str, Any]) -> str:
    """The markdown section for docs/BENCHMARKS.md."""
    lines = [
        "## 3D depth mapping",
        "",
        f"`nice .venv/bin/python benchmarks/bench_depth3d.py --write-docs`, one run on {report['machine']}"
        + (f" ({report['when']})" if report.get("when") else "")
        + (". Every row below comes from that run." if ";" not in report.get("when", "") else "."),
        "ms/frame is wall time of mapping only (frames preloaded); the machine is shared, so wall time is an upper",
        "bound and CPU ms/frame (process time) the steadier figure. small_gicp runs one thread; Open3D and",
        "numpy may use both cores, so their CPU time can exceed their wall time.",
        "ATE RMSE after SE(3) alignment and end drift (first-to-last relative pose error) against the capture's",
        "own poses (ARKit for the iPhone captures, the dataset's ground truth for 7-Scenes), never fed to the mapper.",
        "Seed metrics between consecutive aligned scans (sampled pairs; MSE cm², mean cm, Hausdorff m as the seed",
        "defined them, and restricted to the overlap = nearest neighbour within 5 cm), with the same figures for",
        "the reference-posed scans on the first row.",
        "`ours` = default config: small_gicp GICP of each frame against a local map of the last 12 keyframes",
        "(tracking source: every 2nd pixel at 8 cm voxels, denser below 20 Hz), the registration fused with a",
        "motion prior (gyro rotation and accelerometer dead-reckoned translation from imu.csv, weighed by",
        "small_gicp's Hessian; frames more than 0.05 s apart also get 3 Gauss-Newton steps of GICP with the prior",
        "inside; a frame whose GICP is not trusted gets 10 of them from the prediction before the wider",
        "relocalisation), a restart from the prediction after 3 lost frames, loop closure in a GTSAM Pose3",
        "graph; `ours-no-imu` = the same without imu.csv (a client that streams no inertial samples, the service's",
        "default: a constant-velocity prior instead, see the last subsection); `ours-<backend>` = the same",
        "mapper with another registration back end (the Open3D ones give no Hessian, so no prior fusion);",
        "`seed` = the replica of the paper's pipeline; peers as shipped (KISS-ICP python pipeline on the camera",
        "points, 5 cm voxels; small_gicp GICP frame-to-frame).",
        "",
    ]
    for label, rows in report["captures"].items():
        lines += [f"**{label}**", "",
                  "| method | ATE RMSE cm | end drift cm | ms/frame | CPU ms/frame | lost | MSE cm² | mean cm "
                  "| Hausdorff m | overlap % | overlap RMSE cm |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            c = r.get("clouds") or {}
            lines.append(
                f"| {r['method']} | {fmt(r.get('ate_rmse_cm'))} | {fmt(r.get('end_drift_cm'))} "
                f"| {fmt(r.get('ms_per_frame'), 0)} | {fmt(r.get('cpu_ms_per_frame'), 0)} | {r.get('lost_frames', '')} "
                f"| {fmt(c.get('mse_cm2'))} | {fmt(c.get('mean_cm'), 2)} | {fmt(c.get('hausdorff_m'), 2)} "
                f"| {fmt(100 * c['overlap_fraction'] if 'overlap_fraction' in c else None, 0)} "
                f"| {fmt(c.get('overlap_rmse_cm'), 2)} |"
            )
        lines.append("")
        images = [r["map_image"] for r in rows if r.get("map_image")]
        lines += [f"![{label}: our map from above beside the map at the reference's poses]({img})" for img in images]
        if images:
            lines.append("")
    captures = report["captures"].items()
    ours = [(label, r) for method in ("ours", "ours-no-imu") for label, rows in captures for r in rows
            if r.get("method") == method]
    lines.append("Reach (issue 13: ATE ≤ 3 cm against ARKit, ≤ 2 cm on 7-Scenes, end drift ≤ 2 cm, no lost frames, "
                 "≥ 60 frames/s; crispness = spread p50 of the map about 10 cm plane fits, ours / at the reference's "
                 "poses, `lidarslam eval clouds`):")
    lines.append("")
    for label, r in ours:
        if r["method"] != "ours":
            label = f"{label}, `{r['method']}`"
        if "ate_rmse_cm" in r:
            fps = 1000.0 / r["ms_per_frame"] if r["ms_per_frame"] else float("inf")
            cpu_fps = 1000.0 / r["cpu_ms_per_frame"] if r.get("cpu_ms_per_frame") else float("inf")
            worst = (f", worst frame {fmt(r['cpu_ms_max'], 0)} ms CPU (p99 {fmt(r['cpu_ms_p99'], 0)})"
                     if "cpu_ms_max" in r else "")
            crisp = (f", crispness {fmt(r['crispness']['spread_p50_cm'], 2)} / "
                     f"{fmt(r['crispness_reference']['spread_p50_cm'], 2)} cm"
                     if "crispness" in r and "crispness_reference" in r else "")
            sim3 = f" (Sim3 {fmt(r['sim3_ate_cm'])})" if "sim3_ate_cm" in r else ""
            lines.append(f"- {label}: ATE {fmt(r['ate_rmse_cm'])} cm{sim3}, end drift {fmt(r['end_drift_cm'])} cm, "
                         f"{fmt(fps, 0)} frames/s wall ({fmt(cpu_fps, 0)} by CPU time), {r['lost_frames']} lost"
                         + worst + crisp)
    phased = [(label, "`ours`", rows) for label, rows in report.get("phases", {}).items()]
    phased += [(label, "`ours-no-imu`", rows) for label, rows in report.get("phases_no_imu", {}).items()]
    for label, method, rows in phased:
        ates = [r["ate_rmse_cm"] for r in rows if "ate_rmse_cm" in r]
        if ates:
            lines.append(f"- {label}, {method} on each of the {len(rows)} subsampling phases (every 6th frame from "
                         f"frame 0, 1, ...): ATE median {fmt(float(np.median(ates)))} cm, best {fmt(min(ates))}, worst "
                         f"{fmt(max(ates))} ({', '.join(fmt(a) for a in ates)}); lost frames "
                         f"{', '.join(str(r['lost_frames']) for r in rows)}; CPU ms/frame median "
                         f"{fmt(float(np.median([r['cpu_ms_per_frame'] for r in rows])), 0)}")
    lines.append("")
    if report.get("reference_check"):
        lines += render_reference_check(report["reference_check"])
    return "\n".join(lines) + "\n"


def write_docs(section: str, path: Path) -> None:
    heading = "## 3D depth mapping"
    replace_section(path, heading, section.strip().removeprefix(heading))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/depth3d.json"))
    ap.add_argument("--quick", action="store_true", help="10 Hz stray and 7-Scenes only, fewer methods")
    ap.add_argument("--write-docs", action="store_true", help="replace the section in docs/BENCHMARKS.md")
    ap.add_argument("--from-json", type=Path, help="render an earlier run's JSON instead of running")
    ap.add_argument("--methods", help="comma-separated subset of the methods, e.g. 'ours' (a quick re-measure)")
    ap.add_argument("--phases", type=int, default=6,
                    help="also run ours on stray-office-a @10 Hz at this many subsampling phases (0: none)")
    ap.add_argument("--only", help="comma-separated substrings of the capture labels to run, e.g. 'corridor,7scenes'")
    ap.add_argument("--no-imu", action="store_true",
                    help="only the runs without imu.csv: ours-no-imu on stray-office-a and its phases, ours on "
                         "7-Scenes (which has no IMU)")
    ap.add_argument("--imu-faults", action="store_true",
                    help="only the gyro-fault table: stray-office-a @60 / @10 Hz with its imu.csv biased or its camera-"
                         "IMU rotation wrong, the gyro calibration on and off (printed, and kept in --out)")
    ap.add_argument("--reference-check", action="store_true",
                    help="also measure how far the depth's own optimum lies from each capture's reference "
                         "(lidarslam.depth3d.consistency, on a run without the IMU)")
    args = ap.parse_args()
    if not DATA.exists():
        print(f"no data at {DATA}", file=sys.stderr)
        return 1
    all_methods = ["ours", "ours-small-gicp-vgicp", "ours-open3d-p2plane", "ours-open3d-p2p", "seed", "kiss-icp",
                   "small-gicp-f2f"]
    with_imu_too = ["ours", "ours-no-imu", *all_methods[1:]]  # stray-office-a has imu.csv; 7-Scenes none
    report: dict[str, Any]
    stray = read_capture(DATA / "stray-office-a")
    plan: list[tuple[str, Capture, list[str]]] = [
        ("stray-office-a @10 Hz", stray.subsampled(10.0), with_imu_too),
        ("7scenes-50 (30 Hz)", read_capture(DATA / "7scenes-50"), all_methods),
        ("arkit-raw-object (4 frames)", read_capture(DATA / "arkit-raw-object"), ["ours", "seed", "small-gicp-f2f"]),
        ("7scenes-200 (~6 Hz)", read_capture(DATA / "7scenes-200"), ["ours", "kiss-icp", "small-gicp-f2f"]),
        ("3dscanner-corridor (5 Hz)", read_capture(DATA / "3dscanner-corridor"), ["ours", "small-gicp-f2f"]),
    ]
    if not args.quick:
        # at 60 Hz the seed replica (its map grows every frame) and the Open3D back ends take too long for
        # this shared 2-core machine; they run at 10 Hz above
        at_60 = ["ours", "ours-no-imu", "ours-small-gicp-vgicp", "kiss-icp", "small-gicp-f2f"]
        plan.insert(0, ("stray-office-a @60 Hz", stray, at_60))
    if args.no_imu:
        args.methods = "ours-no-imu,ours"
        plan = [p for p in plan if p[0].startswith(("stray-office-a", "7scenes"))]
    if args.methods:
        keep = set(args.methods.split(","))
        if args.no_imu:  # ours stands for itself only where the capture has no IMU
            plan = [(label, cap, [m for m in methods if m != "ours" or cap.imu is None])
                    for label, cap, methods in plan]
        plan = [(label, cap, [m for m in methods if m in keep]) for label, cap, methods in plan]
    if args.only:
        plan = [p for p in plan if any(part in p[0] for part in args.only.split(","))]
    if args.imu_faults:
        return imu_faults_command(stray, args.out, args.from_json)
    if args.from_json:
        report = json.loads(args.from_json.read_text())
        if args.write_docs:
            write_docs(render(report), Path(__file__).resolve().parents[1] / "docs" / "BENCHMARKS.md")
        print(render(report))
        return 0
    report = {"machine": f"{os.cpu_count()} cores shared with other jobs", "captures": {},
              "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    for label, cap, methods in plan:
        report["captures"][label] = bench_capture(label, preload(cap), methods)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    if args.reference_check:
        report["reference_check"] = {label: reference_check(label, preload(cap)) for label, cap, _ in plan}
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    if args.phases > 0:
        if not args.no_imu:
            report["phases"] = {"stray-office-a @10 Hz": bench_phases(stray, 10.0, args.phases)}
        report["phases_no_imu"] = {"stray-office-a @10 Hz": bench_phases(stray, 10.0, args.phases, use_imu=False)}
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    if args.write_docs:
        write_docs(render(report), Path(__file__).resolve().parents[1] / "docs" / "BENCHMARKS.md")
    print(render(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
