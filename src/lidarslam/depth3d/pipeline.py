"""Run a mapper over a capture: the library side of ``lidarslam map3d`` and the benchmark.

``run_capture`` maps every frame (a callback reports progress) and keeps sample scans for the cloud metrics;
:mod:`lidarslam.experiments.depth_run` scores the run.

A frame that cannot be read (a corrupt, truncated or wrong-size image) or that the mapper rejects (a stamp that
does not follow) is a *bad frame*: with ``on_bad_frame="skip"`` (the default) it is left out, reported to the
``warn`` callback with its index and the reason, and counted (``RunResult.bad_frames``); with ``"fail"`` its
error ends the run, as before.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from lidarslam.depth3d import cloud
from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.mapper import make_mapper
from lidarslam.depth3d.mapper_base import DepthMapper
from lidarslam.errors import ConfigError, DepthError, ReaderError
from lidarslam.types.depth import Capture, DepthFrame


@dataclass(eq=False)
class RunResult:
    """A mapped capture: the mapper (trajectory, map, mesh), timing, and sample scans for the cloud metrics."""

    mapper: DepthMapper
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
                warn: Callable[[str], None] | None = None, mapper: DepthMapper | None = None) -> RunResult:
    """Map every frame of ``capture``; keeps ``max_samples`` consecutive pairs of scans for the cloud metrics.

    Timing covers ``add_frame`` only (not reading the frames from disk). A bad frame (see the module docstring)
    is skipped and passed to ``warn`` as one line naming it, or with ``on_bad_frame="fail"`` raises.
    ``mapper``: one to go on with (:func:`lidarslam.depth3d.mapper.continue_mapper`: its config and IMU samples;
    ``config`` and ``use_imu`` are then not read), else a new one.
    """
    if on_bad_frame not in BAD_FRAME_POLICIES:
        raise ConfigError(f"on_bad_frame must be one of {', '.join(BAD_FRAME_POLICIES)}, got {on_bad_frame!r}")
    if mapper is None:
        mapper = make_mapper(config or MapperConfig(), imu=capture.imu if use_imu else None)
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
