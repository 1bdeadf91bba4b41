"""Score a depth run (:func:`lidarslam.depth3d.pipeline.run_capture`): the metrics of ``lidarslam map3d``.

``evaluate_run`` scores the trajectory against the capture's reference poses (ATE after SE(3) alignment, RPE, end
drift) and gives the seed's cloud metrics between consecutive aligned scans and the map's crispness
(:mod:`lidarslam.eval.crispness`), for the estimated poses and, beside them, for the reference poses.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d.mapper_base import DepthMapper
from lidarslam.depth3d.pipeline import RunResult
from lidarslam.errors import LidarSlamError
from lidarslam.eval.clouds import cloud_metrics
from lidarslam.eval.crispness import map_crispness
from lidarslam.eval.trajectory import ate, end_drift_m, rpe
from lidarslam.geometry.se3 import transform_points_3d
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.types.depth import Capture


def poses_at(traj: Trajectory, stamps: NDArray[np.float64] | list[float],
             tol_s: float = 1e-6) -> list[NDArray[np.float64] | None]:
    """The poses (4, 4) of ``traj`` at exactly these stamps (within ``tol_s``), None where it has none."""
    out: list[NDArray[np.float64] | None] = []
    for t in stamps:
        k = int(np.searchsorted(traj.stamps, t - tol_s))
        out.append(traj.poses[k] if k < len(traj) and abs(traj.stamps[k] - t) <= tol_s else None)
    return out


def consecutive_metrics(result: RunResult, traj: Trajectory) -> dict[str, float]:
    """The seed's metrics over the sampled consecutive pairs posed by ``traj`` (its poses at the frames' stamps)."""
    rows = []
    idx = result.sample_indices
    poses = poses_at(traj, result.sample_stamps)
    for a in range(len(idx) - 1):
        Ta, Tb = poses[a], poses[a + 1]
        if idx[a + 1] != idx[a] + 1 or Ta is None or Tb is None:
            continue
        pa = transform_points_3d(Ta, result.sample_points[a])
        pb = transform_points_3d(Tb, result.sample_points[a + 1])
        if len(pa) and len(pb):
            rows.append(cloud_metrics(pb, pa).as_dict())
    if not rows:
        return {}
    out = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0] if k not in ("pairs", "hausdorff_m")}
    out["hausdorff_m"] = float(np.median([r["hausdorff_m"] for r in rows]))
    out["pairs"] = float(len(rows))
    return out


def evaluate_run(result: RunResult, capture: Capture, *, maps: tuple[NDArray[np.float64],
                 NDArray[np.float64] | None] | None = None) -> dict[str, Any]:
    """metrics.json content: frames, timing, lost frames, and when there is a reference, ATE/RPE/drift and the
    seed's cloud metrics for the estimate and for the reference poses."""
    stats = result.mapper.stats()
    est = result.mapper.trajectory()
    metrics: dict[str, Any] = {
        "capture": capture.name,
        "format": capture.format,
        "frames": result.frames,
        "tracked_frames": stats.frames,
        "processing_s": round(result.processing_s, 4),
        "frames_per_s": round(result.frames_per_s, 3),
        "ms_per_frame": round(1000.0 * result.processing_s / max(result.frames, 1), 3),
        "cpu_ms_per_frame": round(1000.0 * result.cpu_s / max(result.frames, 1), 3),
        "lost_frames": stats.lost_frames,
        "bad_frames": len(result.bad_frames),
        "skipped_frames": stats.skipped_frames,
        "relocalized_frames": stats.relocalized_frames,
        "restarted_frames": stats.restarted_frames,
        "keyframes": stats.keyframes,
        "loop_closures": stats.loop_closures,
        "refined_edges": result.mapper.refined_edges,
        "mode": result.mapper.config.mode,
        "backend": result.mapper.config.registration.backend if result.mapper.config.mode == "default" else "seed",
        "notes": list(capture.notes) + [f"frame {i} skipped: {why}" for i, why in result.bad_frames[:20]]
        + list(stats.skipped[:20]),
    }
    calibrator = getattr(result.mapper, "gyro_calibrator", None)
    if calibrator is not None and calibrator.fit is not None:  # the gyro checked against the depth
        metrics["gyro_calibration"] = calibrator.fit.as_dict()
    ref = capture.reference
    if isinstance(ref, Trajectory) and len(est) >= 3:
        try:
            a = ate(est, ref, alignment="se3")
            r = rpe(est, ref, delta=1)
            metrics.update({
                "ate_rmse_m": a.rmse_m, "ate_mean_m": a.mean_m, "ate_max_m": a.max_m, "ate_pairs": a.pairs,
                "rpe_trans_rmse_m": r.trans_rmse_m, "rpe_rot_rmse_deg": r.rot_rmse_deg,
                "end_drift_m": end_drift_m(est, ref),
            })
        except LidarSlamError as err:
            metrics["eval_error"] = str(err)
    metrics["clouds_estimate"] = consecutive_metrics(result, est)
    if isinstance(ref, Trajectory):
        metrics["clouds_reference"] = consecutive_metrics(result, ref)
    if maps is None:
        maps = reference_maps(result.mapper, ref if isinstance(ref, Trajectory) else None)
    metrics.update(crispness_metrics(*maps))
    return metrics


def reference_keyframe_poses(mapper: DepthMapper, reference: Trajectory) -> NDArray[np.float64] | None:
    """(K, 4, 4) the reference's poses of the mapper's keyframes (by stamp), or None when one has none."""
    poses = poses_at(reference, [kf.stamp for kf in mapper.keyframes])
    if not poses or any(T is None for T in poses):
        return None
    return np.stack([T for T in poses if T is not None])


def reference_maps(mapper: DepthMapper, reference: Trajectory | None) -> tuple[NDArray[np.float64],
                                                                          NDArray[np.float64] | None]:
    """(the map as written, the same keyframes' map at the reference's poses or None without them)."""
    own = mapper.map_points()
    if mapper.config.mode == "seed" or not mapper.keyframes or reference is None:
        return own, None
    ref_poses = reference_keyframe_poses(mapper, reference)
    return own, None if ref_poses is None else mapper.map_points(keyframe_poses=ref_poses)


def crispness_metrics(own: NDArray[np.float64], at_reference: NDArray[np.float64] | None) -> dict[str, Any]:
    """metrics.json's ``crispness`` of the map ``own`` (M, 3) and ``crispness_reference`` of the map at the
    reference's poses (when given); an error (too few points) is noted instead."""
    out: dict[str, Any] = {}
    for key, pts in (("crispness", own), ("crispness_reference", at_reference)):
        if pts is None:
            continue
        try:
            out[key] = map_crispness(pts).as_dict()
        except LidarSlamError as err:
            out[f"{key}_error"] = str(err)
    return out
