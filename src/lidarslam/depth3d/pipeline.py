"""Run a mapper over a capture and score it: the library side of ``lidarslam map3d`` and the benchmark.

``run_capture`` maps every frame (a callback reports progress), ``evaluate_run`` scores the trajectory against
the capture's reference poses (ATE after SE(3) alignment, RPE, end drift) and gives the seed's cloud metrics
between consecutive aligned scans and the map's crispness (:mod:`lidarslam.eval.crispness`), for the estimated
poses and, beside them, for the reference poses.

A frame that cannot be read (a corrupt, truncated or wrong-size image) or that the mapper rejects (a stamp that
does not follow) is a *bad frame*: with ``on_bad_frame="skip"`` (the default) it is left out, reported to the
``warn`` callback with its index and the reason, and counted (``RunResult.bad_frames``); with ``"fail"`` its
error ends the run, as before.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d import cloud
from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.frame import Capture, DepthFrame
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.errors import ConfigError, DepthError, LidarSlamError, ReaderError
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
    sample_stamps: list[float] = field(default_factory=list)
    bad_frames: list[tuple[int, str]] = field(default_factory=list)  # (capture index, why), skipped

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.processing_s if self.processing_s > 0 else float("inf")


BAD_FRAME_POLICIES = ("skip", "fail")

def run_capture(capture: Capture, config: MapperConfig | None = None, *, use_imu: bool = True,
                on_frame: Callable[[int, int], None] | None = None, max_samples: int = 60,
                sample_voxel_m: float = 0.02, on_bad_frame: Literal["skip", "fail"] = "skip",
                warn: Callable[[str], None] | None = None, mapper: Mapper3D | None = None) -> RunResult:
    """Map every frame of ``capture``; keeps ``max_samples`` consecutive pairs of scans for the cloud metrics.

    Timing covers ``add_frame`` only (not reading the frames from disk). A bad frame (see the module docstring)
    is skipped and passed to ``warn`` as one line naming it, or with ``on_bad_frame="fail"`` raises.
    ``mapper``: one to go on with (:meth:`Mapper3D.continuing`: its config and IMU samples; ``config`` and
    ``use_imu`` are then not read), else a new one.
    """
    if on_bad_frame not in BAD_FRAME_POLICIES:
        raise ConfigError(f"on_bad_frame must be one of {', '.join(BAD_FRAME_POLICIES)}, got {on_bad_frame!r}")
    if mapper is None:
        mapper = Mapper3D(config or MapperConfig(), imu=capture.imu if use_imu else None)
    cfg = mapper.config
    n = len(capture.frames)
    if n == 0:
        raise DepthError(f"capture {capture.name} has no frames")
    every = max(1, (n - 1) // max_samples)
    sampled = {i for k in range(0, n - 1, every) for i in (k, k + 1)}
    result = RunResult(mapper, 0.0, 0)
    elapsed = cpu = 0.0
    for i in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            frame = capture.frames[i]
            t0, c0 = time.perf_counter(), time.process_time()
            mapper.add_frame(frame)
        except (ReaderError, DepthError) as err:  # add_frame checks a frame before it changes any state
            if on_bad_frame == "fail":
                raise
            result.bad_frames.append((i, str(err)))
            if warn is not None:
                warn(f"frame {i} of {capture.name} skipped: {err}")
        else:
            if i in sampled:
                result.sample_indices.append(i)
                result.sample_stamps.append(frame.stamp)
                result.sample_points.append(_scan_points(frame, cfg, sample_voxel_m))
        elapsed += time.perf_counter() - t0
        cpu += time.process_time() - c0
        result.frame_cpu_ms.append(1000.0 * (time.process_time() - c0))
        if on_frame is not None:
            on_frame(i + 1, n)
    t0, c0 = time.perf_counter(), time.process_time()
    mapper.finish()  # the final refinement of all keyframes
    result.processing_s = elapsed + time.perf_counter() - t0
    result.cpu_s = cpu + time.process_time() - c0
    result.frames = n
    if len(result.bad_frames) == n:
        raise DepthError(f"capture {capture.name}: none of its {n} frames could be read (first: "
                         f"{result.bad_frames[0][1]})")
    return result


def _scan_points(frame: DepthFrame, cfg: MapperConfig, voxel_m: float) -> NDArray[np.float64]:
    p = cfg.preprocess
    stride = p.stride if p.stride > 0 else max(1, round(frame.shape[1] / 256))
    pts = frame.points(min_confidence=p.min_confidence, min_depth_m=p.min_depth_m, max_depth_m=p.max_depth_m,
                       stride=stride)
    return cloud.voxel_downsample(pts, voxel_m)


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
    from lidarslam.eval.clouds import cloud_metrics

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


def reference_keyframe_poses(mapper: Mapper3D, reference: Trajectory) -> NDArray[np.float64] | None:
    """(K, 4, 4) the reference's poses of the mapper's keyframes (by stamp), or None when one has none."""
    poses = poses_at(reference, [kf.stamp for kf in mapper.keyframes])
    if not poses or any(T is None for T in poses):
        return None
    return np.stack([T for T in poses if T is not None])


def reference_maps(mapper: Mapper3D, reference: Trajectory | None) -> tuple[NDArray[np.float64],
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
    from lidarslam.eval.crispness import map_crispness

    out: dict[str, Any] = {}
    for key, pts in (("crispness", own), ("crispness_reference", at_reference)):
        if pts is None:
            continue
        try:
            out[key] = map_crispness(pts).as_dict()
        except LidarSlamError as err:
            out[f"{key}_error"] = str(err)
    return out
