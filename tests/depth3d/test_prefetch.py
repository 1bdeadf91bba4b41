"""Frames read ahead on another thread (depth3d/prefetch.py): the same frames in order, the same errors at the
same frame, the reading thread's CPU time kept out of the mapper's, and the same run as reading inline."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from lidarslam.depth3d import pipeline
from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.pipeline import run_capture
from lidarslam.depth3d.prefetch import FramePrefetcher, can_prefetch
from lidarslam.errors import ReaderError
from lidarslam.io.depth_registry import read_capture
from lidarslam.io.stray import write_stray
from lidarslam.sim.depth_camera import synthetic_frames
from lidarslam.types.depth import DepthFrame, LazyFrames

pytestmark = pytest.mark.skipif(not hasattr(time, "pthread_getcpuclockid"), reason="no per-thread CPU clocks")


class Recorder:
    """frames[i] that records which thread read it, and raises ReaderError for the ``bad`` ones."""

    def __init__(self, frames: list[DepthFrame], bad: frozenset[int] = frozenset()) -> None:
        self.frames, self.bad = frames, bad
        self.threads: list[int] = []

    def __call__(self, i: int) -> DepthFrame:
        self.threads.append(threading.get_ident())
        if i in self.bad:
            raise ReaderError(f"frame {i}: broken")
        return self.frames[i]


def test_frames_come_in_order_and_errors_at_their_frame() -> None:
    frames = synthetic_frames(12, shape=(24, 32))
    load = Recorder(frames, bad=frozenset({3, 7}))
    got: list[int | str] = []
    with FramePrefetcher(LazyFrames(len(frames), load), ahead=4) as ahead:
        for i in range(len(frames)):
            try:
                got.append(ahead.get(i).index)
            except ReaderError as err:
                got.append(str(err))
        with pytest.raises(IndexError):
            ahead.get(0)  # in order only
    assert got == [0, 1, 2, "frame 3: broken", 4, 5, 6, "frame 7: broken", 8, 9, 10, 11]
    assert len(set(load.threads)) == 1 and load.threads[0] != threading.get_ident()  # one reading thread


def test_reads_at_most_ahead_frames_before_they_are_asked_for() -> None:
    frames = synthetic_frames(20, shape=(24, 32))
    load = Recorder(frames)
    with FramePrefetcher(LazyFrames(len(frames), load), ahead=3) as ahead:
        ahead.get(0)
        time.sleep(0.2)
        assert len(load.threads) <= 4  # frame 0 and the three after it
    assert len(load.threads) <= 4  # leaving drops the rest unread


def test_the_reading_thread_counts_its_own_cpu_time() -> None:
    def busy(i: int) -> DepthFrame:
        end = time.thread_time() + 0.05
        while time.thread_time() < end:
            pass
        return frames[i]

    frames = synthetic_frames(4, shape=(24, 32))
    with FramePrefetcher(LazyFrames(len(frames), busy), ahead=4) as ahead:
        for i in range(4):
            ahead.get(i)
        assert ahead.cpu_s() >= 0.2


def test_only_readers_of_one_file_a_frame_are_read_ahead() -> None:
    assert can_prefetch("stray") and can_prefetch("7scenes") and can_prefetch("tum-rgbd")
    assert not can_prefetch("rosbag")  # a bag's SQLite handle stays on the thread that opened it


def test_a_run_read_ahead_is_the_run_read_inline(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "room"
    write_stray(root, synthetic_frames(30, shape=(96, 128), rate_hz=30.0), color_size=(1920, 1440))
    ahead = run_capture(read_capture(root), MapperConfig())
    monkeypatch.setattr(pipeline, "can_prefetch", lambda name: False)
    inline = run_capture(read_capture(root), MapperConfig())
    np.testing.assert_array_equal(ahead.mapper.trajectory().poses, inline.mapper.trajectory().poses)
    np.testing.assert_array_equal(ahead.mapper.map_points(), inline.mapper.map_points())
    assert ahead.sample_indices == inline.sample_indices and len(ahead.frame_cpu_ms) == 30
