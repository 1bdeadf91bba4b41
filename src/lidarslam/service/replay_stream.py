"""A recorded capture streamed to the service like a live sensor (the library side of ``lidarslam replay``).

:func:`plan_replay` picks the frames to send (every N-th, the first N) and each depth frame's inertial samples;
:func:`send_frames` sends them to a session at the capture's own pace, at a fixed rate or as fast as the service
accepts them, and measures each upload. What the user sees (the live-view URL, the progress bars, the summary)
is the command's (:mod:`lidarslam.cli.replay`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from lidarslam.service.captures import LoadedCapture, add_imu_params, frame_upload
from lidarslam.service.client import ImuChunker, ServiceClient


@dataclass(frozen=True)
class ReplayOptions:
    """rate: frames a second (None: the capture's own pace; 0: as fast as the service accepts them); limit: the
    first N frames only (0: all); every: every N-th frame; imu: a depth capture's IMU samples sent along."""

    rate: float | None = None
    limit: int = 0
    every: int = 1
    imu: bool = True


@dataclass(frozen=True)
class ReplayPlan:
    """The frames to send (lazy for depth: read from disk as they are sent), how many, the chunker of the
    inertial samples each depth frame carries (None: none)."""

    capture: LoadedCapture
    frames: Sequence[Any]
    count: int
    chunker: ImuChunker | None

    @property
    def kind(self) -> str:
        return self.capture.kind

    def span_s(self) -> float:
        """Seconds from the first frame sent to the last, by their stamps."""
        return float(self.frames[self.count - 1].stamp) - float(self.frames[0].stamp)


@dataclass
class SendStats:
    """What :func:`send_frames` measured: when it started (monotonic s), upload_s from then to the last answer,
    each upload's latency (ms), the IMU samples sent."""

    started: float = 0.0
    upload_s: float = 0.0
    latencies_ms: list[float] = field(default_factory=list)
    imu_samples: int = 0


def plan_replay(capture: LoadedCapture, options: ReplayOptions) -> ReplayPlan:
    """The frames of ``capture`` to send under ``options``; a depth capture's IMU samples add their session
    parameters to ``capture.params`` (the camera-IMU rotation, the accelerometer sign)."""
    all_frames = capture.frames
    picked = range(0, len(all_frames), options.every)
    frames: Sequence[Any] = all_frames
    if options.every > 1 and capture.kind == "lidar2d":
        frames = [all_frames[i] for i in picked]
    elif options.every > 1 and capture.kind == "depth":  # lazy: frames are read from disk as they are sent
        from lidarslam.types.depth import LazyFrames

        frames = LazyFrames(len(picked), lambda i: all_frames[picked[i]])
    count = min(len(frames), options.limit) if options.limit > 0 else len(frames)
    chunker = None
    if capture.kind == "depth" and capture.imu is not None and options.imu:  # each frame: the samples since the last
        add_imu_params(capture.params, capture.imu)
        chunker = ImuChunker(capture.imu)
    return ReplayPlan(capture, frames, count, chunker)


def send_frames(client: ServiceClient, sid: str, plan: ReplayPlan, rate: float | None,
                on_sent: Callable[[int, float], None] | None = None) -> SendStats:  # fmt: skip
    """Send the plan's frames to session ``sid`` in order: at their own stamps (``rate`` None), at ``rate`` a
    second, or as fast as accepted (0); ``on_sent(frames sent, seconds since the start)`` after each."""
    frames, stats = plan.frames, SendStats()
    stamp0 = float(frames[0].stamp)
    start = stats.started = time.monotonic()
    for i in range(plan.count):
        frame = frames[i]
        due = start + (frame.stamp - stamp0 if rate is None else (i / rate if rate > 0 else 0.0))
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        t0 = time.perf_counter()
        chunk = plan.chunker.next(float(frame.stamp)) if plan.chunker is not None else None
        stats.imu_samples += len(chunk.stamps) if chunk is not None else 0
        client.send(sid, frame_upload(plan.capture, i, frame, chunk))
        stats.latencies_ms.append((time.perf_counter() - t0) * 1000.0)
        if on_sent is not None:
            on_sent(i + 1, time.monotonic() - start)
    stats.upload_s = time.monotonic() - start
    return stats
