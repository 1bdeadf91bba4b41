"""Frames read ahead of the mapper: a capture's next frames decoded on one background thread while the mapper
tracks the current one (PNG decoding releases the GIL, so on two cores reading costs the run no wall time).

:class:`FramePrefetcher` hands the frames out in order, each as ``frames[i]`` gives it: the same frame, or the
same error (a :class:`~lidarslam.errors.ReaderError` naming a corrupt file) raised when that frame is asked for,
so a run skips or fails on it exactly as without reading ahead. One thread reads every frame, one at a time, in
order: a reader need not be thread-safe, only free of state tied to the thread that opened it (a ROS bag's
SQLite handle is: :data:`PREFETCH_FORMATS` names the readers that read each frame from its own file).
:meth:`FramePrefetcher.cpu_s` is the reading thread's CPU time, which the run leaves out of the mapper's.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from types import TracebackType

from lidarslam.types.depth import DepthFrame

#: Capture formats whose frames load from their own files, holding no open handle (lidarslam.io's readers).
PREFETCH_FORMATS = frozenset({"stray", "arkit-raw", "3dscanner", "7scenes", "tum-rgbd"})


def can_prefetch(capture_format: str) -> bool:
    """Whether frames of this format may be read on another thread (and the platform gives per-thread CPU
    clocks, so the mapper's CPU time stays its own)."""
    return capture_format in PREFETCH_FORMATS and hasattr(time, "pthread_getcpuclockid")


class FramePrefetcher:
    """``frames[i]`` for i = 0, 1, ... in order (:meth:`get`), up to ``ahead`` of them read in advance on one thread.
    Use it as a context manager: leaving it drops the frames not yet asked for."""

    def __init__(self, frames: Sequence[DepthFrame], *, ahead: int = 8) -> None:
        self._frames = frames
        self._ahead = max(1, ahead)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lidarslam-frames")
        self._clock = self._pool.submit(lambda: time.pthread_getcpuclockid(threading.get_ident())).result()
        self._pending: deque[Future[DepthFrame]] = deque()
        self._asked = 0  # frames handed out
        self._queued = 0  # frames submitted
        self._fill()

    def _fill(self) -> None:
        while self._queued < len(self._frames) and self._queued - self._asked < self._ahead:
            self._pending.append(self._pool.submit(self._frames.__getitem__, self._queued))
            self._queued += 1

    def get(self, i: int) -> DepthFrame:
        """Frame ``i`` (the next one in order), or the error reading it raised."""
        if i != self._asked or not self._pending:
            raise IndexError(f"frames are handed out in order: asked for {i}, the next is {self._asked}")
        future = self._pending.popleft()
        self._asked += 1
        self._fill()
        return future.result()

    def cpu_s(self) -> float:
        """CPU seconds the reading thread has used so far."""
        return time.clock_gettime(self._clock)

    def close(self) -> None:
        """Drop the frames not asked for and stop the thread (after the frame it is reading)."""
        for future in self._pending:
            future.cancel()
        self._pending.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> FramePrefetcher:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
