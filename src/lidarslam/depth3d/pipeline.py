"""Run a mapper over a capture and score it: the library side of ``lidarslam map3d`` and the benchmark.

``run_capture`` maps every frame (a callback reports progress), ``evaluate_run`` scores the trajectory against
the capture's reference poses (ATE after SE(3) alignment, RPE, end drift) and gives the seed's cloud metrics
between consecutive aligned scans, for the estimated poses and, beside them, for the reference poses.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d import cloud
from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.frame import Capture, DepthFrame
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.errors import DepthError, LidarSlamError
from lidarslam.geometry.se3 import transform_points_3d
from lidarslam.geometry.trajectory import Trajectory


@dataclass(eq=False)
class RunResult:
    """A mapped capture: the mapper (trajectory, map, mesh), timing, and sample scans for the cloud metrics."""

    mapper: Mapper3D
    processing_s: float
    frames: int
    sample_indices: list[int] = field(default_factory=list)
    cpu_s: float = 0.0  # process CPU time of add_frame (wall time inflates on a shared machine)
    frame_cpu_ms: list[float] = field(default_factory=list)  # CPU time of each add_frame, ms (the worst case)
    sample_points: list[NDArray[np.float64]] = field(default_factory=list)

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.processing_s if self.processing_s > 0 else float("inf")


def run_capture(capture: Capture, config: MapperConfig | None = None, *, use_imu: bool = True,
                on_frame: Callable[[int, int], None] | None = None, max_samples: int = 60,
                sample_voxel_m: float = 0.02) -> RunResult:
    """Map every frame of ``capture``; keeps ``max_samples`` consecutive pairs of scans for the cloud metrics.

    Timing covers ``add_frame`` only (not reading the frames from disk).
    """
    cfg = config or MapperConfig()
    mapper = Mapper3D(cfg, imu=capture.imu if use_imu else None)
    n = len(capture.frames)
    if n == 0:
        raise DepthError(f"capture {capture.name} has no frames")
    every = max(1, (n - 1) // max_samples)
    sampled = {i for k in range(0, n - 1, every) for i in (k, k + 1)}
    result = RunResult(mapper, 0.0, 0)
    elapsed = cpu = 0.0
    for i in range(n):
        frame = capture.frames[i]
        t0, c0 = time.perf_counter(), time.process_time()
        mapper.add_frame(frame)
        elapsed += time.perf_counter() - t0
        cpu += time.process_time() - c0
        result.frame_cpu_ms.append(1000.0 * (time.process_time() - c0))
        if i in sampled:
            result.sample_indices.append(i)
            result.sample_points.append(_scan_points(frame, cfg, sample_voxel_m))
        if on_frame is not None:
            on_frame(i + 1, n)
    result.processing_s = elapsed
    result.cpu_s = cpu
    result.frames = n
    return result


def _scan_points(frame: DepthFrame, cfg: MapperConfig, voxel_m: float) -> NDArray[np.float64]:
    p = cfg.preprocess
    stride = p.stride if p.stride > 0 else max(1, round(frame.shape[1] / 256))
    pts = frame.points(min_confidence=p.min_confidence, min_depth_m=p.min_depth_m, max_depth_m=p.max_depth_m,
                       stride=stride)
    return cloud.voxel_downsample(pts, voxel_m)


def consecutive_metrics(result: RunResult, poses: NDArray[np.float64]) -> dict[str, float]:
    """The seed's metrics over the sampled consecutive pairs posed by ``poses`` (N, 4, 4), one per frame."""
    from lidarslam.eval.clouds import cloud_metrics

    rows = []
    idx = result.sample_indices
    for a in range(len(idx) - 1):
        i, j = idx[a], idx[a + 1]
        if j != i + 1:
            continue
        pa = transform_points_3d(poses[i], result.sample_points[a])
        pb = transform_points_3d(poses[j], result.sample_points[a + 1])
        if len(pa) and len(pb):
            rows.append(cloud_metrics(pb, pa).as_dict())
    if not rows:
        return {}
    out = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0] if k not in ("pairs", "hausdorff_m")}
    out["hausdorff_m"] = float(np.median([r["hausdorff_m"] for r in rows]))
    out["pairs"] = float(len(rows))
    return out


def evaluate_run(result: RunResult, capture: Capture) -> dict[str, Any]:
    """metrics.json content: frames, timing, lost frames, and when there is a reference, ATE/RPE/drift and the
    seed's cloud metrics for the estimate and for the reference poses."""
    from lidarslam.eval.trajectory import ate, end_drift_m, rpe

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
        "skipped_frames": stats.skipped_frames,
        "relocalized_frames": stats.relocalized_frames,
        "restarted_frames": stats.restarted_frames,
        "keyframes": stats.keyframes,
        "loop_closures": stats.loop_closures,
        "mode": result.mapper.config.mode,
        "backend": result.mapper.config.registration.backend if result.mapper.config.mode == "default" else "seed",
        "notes": list(capture.notes) + list(stats.skipped[:20]),
    }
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
    if len(est) == result.frames:
        metrics["clouds_estimate"] = consecutive_metrics(result, est.poses)
    if isinstance(ref, Trajectory) and len(ref) == result.frames:
        metrics["clouds_reference"] = consecutive_metrics(result, ref.poses)
    return metrics
