"""Continuing a saved 3D map (issue 18): a second session of the synthetic room, started elsewhere in it, found in
the saved map, mapped on in its frame, and the result one map (the sessions' keyframes joined by loops, no doubled
walls) that saves and continues again."""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from lidarslam.depth3d import continuation
from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.mapfile import SavedMap3D, load_map3d
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.depth3d.pipeline import RunResult, run_capture
from lidarslam.depth3d.relocalize import LocalizedFrame
from lidarslam.errors import DepthError
from lidarslam.eval.trajectory import ate
from lidarslam.geometry.se3 import se3_inverse
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.sim.depth_camera import BoxScene, box_room, render_depth, sweep_trajectory, synthetic_frames
from lidarslam.types.depth import Capture, DepthFrame

SHAPE = (96, 128)
K = np.array([[0.8 * 128, 0.0, 64.0], [0.0, 0.8 * 128, 48.0], [0.0, 0.0, 1.0]])


def walked_back(n: int, *, seed: int, scene: BoxScene | None = None) -> list[DepthFrame]:
    """The sweep walked the other way, from its end: a session that starts where the first one ended (0.4 m
    and 120 degrees of view from the first's start), its stamps from 0 again."""
    rng = np.random.default_rng(seed)
    world = scene or box_room()
    poses = sweep_trajectory(n)[::-1]
    return [DepthFrame(render_depth(world, K, T, SHAPE, noise_m=0.002, rng=rng), K, k / 30.0, k,
                       np.full(SHAPE, 2, np.uint8), T) for k, T in enumerate(poses)]  # fmt: skip


@pytest.fixture(scope="module")
def first() -> tuple[SavedMap3D, np.ndarray]:
    """(the first session's saved map, T_map_world: the map's frame is its first camera)."""
    frames = synthetic_frames(40, noise_m=0.002, seed=1)
    mapper = run_capture(Capture("first", frames), MapperConfig()).mapper
    assert frames[0].T_world_camera is not None
    return mapper.saved_map(), se3_inverse(frames[0].T_world_camera)


@pytest.fixture(scope="module")
def second() -> list[DepthFrame]:
    return walked_back(40, seed=7)


@pytest.fixture(scope="module")
def start(first: tuple[SavedMap3D, np.ndarray], second: list[DepthFrame]) -> continuation.SessionStart:
    saved, _ = first
    relocalization_map = continuation.relocalization_map(saved)
    return continuation.localize_start(relocalization_map, Capture("second", second), saved.mapper_config().preprocess)


@pytest.fixture(scope="module")
def continued(first: tuple[SavedMap3D, np.ndarray], second: list[DepthFrame],
              start: continuation.SessionStart) -> RunResult:  # fmt: skip
    return continuation.continue_capture(first[0], Capture("second", second), start)


def _truth(frames: list[DepthFrame], T_map_world: np.ndarray) -> Trajectory:
    return Trajectory(np.array([f.stamp for f in frames]),
                      np.stack([T_map_world @ f.T_world_camera for f in frames if f.T_world_camera is not None]))


def test_the_second_session_is_found_in_the_saved_map(first: tuple[SavedMap3D, np.ndarray], second: list[DepthFrame],
                                                      start: continuation.SessionStart) -> None:  # fmt: skip
    _, T_map_world = first
    assert start.frame <= 2 and start.score > 0.8
    truth = T_map_world @ second[start.frame].T_world_camera
    assert np.linalg.norm(start.T_map_camera[:3, 3] - truth[:3, 3]) < 0.05


def test_the_continued_trajectory_is_in_the_saved_maps_frame(first: tuple[SavedMap3D, np.ndarray],
                                                             second: list[DepthFrame], continued: RunResult,
                                                             start: continuation.SessionStart) -> None:  # fmt: skip
    est = continued.mapper.trajectory()
    assert len(est) == len(second) - start.frame and continued.mapper.stats().lost_frames == 0
    truth = _truth(second, first[1])
    assert ate(est, truth, alignment="none").rmse_m < 0.02  # no alignment: the map's own frame
    assert ate(est, truth).rmse_m < 0.02


def test_the_continued_map_is_one_map(first: tuple[SavedMap3D, np.ndarray], continued: RunResult) -> None:
    saved, _ = first
    mapper = continued.mapper
    n = len(saved.keyframes)
    assert [kf.session for kf in mapper.keyframes] == [0] * n + [1] * (len(mapper.keyframes) - n)
    assert len(mapper.keyframes) > n and mapper.edges[: len(saved.edges)] != []
    between = [e for e in mapper.edges[len(saved.edges):] if e.loop and e.i < n <= e.j]
    assert len(between) >= 3  # the link to the map and loops closed between the sessions
    old = Mapper3D(saved.mapper_config())
    old.keyframes = list(saved.keyframes)
    # the same room seen again: a doubled map would hold about twice the points
    assert len(mapper.map_points()) < 1.25 * len(old.map_points())
    # the saved keyframes moved little (the graph kept the saved shape)
    moved = [np.linalg.norm(a.T_world_camera[:3, 3] - b.T_world_camera[:3, 3])
             for a, b in zip(mapper.keyframes[:n], saved.keyframes, strict=True)]  # fmt: skip
    assert max(moved) < 0.01


def test_the_continued_map_saves_and_continues_again(first: tuple[SavedMap3D, np.ndarray], continued: RunResult,
                                                     tmp_path: Path) -> None:  # fmt: skip
    continued.mapper.saved_map().save(tmp_path)
    both = load_map3d(tmp_path)
    assert both.sessions == 2 and len(both.keyframes) == len(continued.mapper.keyframes)
    assert len(both.edges) == len(continued.mapper.edges)
    third = synthetic_frames(12, noise_m=0.002, seed=3)[:6]  # the first session's start, seen once more
    T_map_camera = first[1] @ third[0].T_world_camera
    mapper = Mapper3D.continuing(both, T_map_camera)
    for frame in third:
        mapper.add_frame(frame)
    assert mapper.session == 2 and mapper.keyframes[-1].session == 2
    assert ate(mapper.trajectory(), _truth(third, first[1]), alignment="none").rmse_m < 0.02


def test_a_pickled_continuing_mapper_goes_on_to_the_identical_result(first: tuple[SavedMap3D, np.ndarray],
                                                                      second: list[DepthFrame],
                                                                      start: continuation.SessionStart) -> None:
    frames = second[start.frame : start.frame + 8]
    straight = Mapper3D.continuing(first[0], start.T_map_camera)
    for frame in frames:
        straight.add_frame(frame)
    half = Mapper3D.continuing(first[0], start.T_map_camera)
    for frame in frames[:4]:
        half.add_frame(frame)
    copy = pickle.loads(pickle.dumps(half))
    for frame in frames[4:]:
        copy.add_frame(frame)
    np.testing.assert_array_equal(copy.trajectory().poses, straight.trajectory().poses)


def test_a_capture_of_another_place_is_refused(first: tuple[SavedMap3D, np.ndarray]) -> None:
    saved, _ = first
    # a corridor with one box (the bare room itself is found: its walls are the furnished room's)
    corridor = BoxScene(np.array([[-3.0, -0.8, 0.0], [3.0, 0.8, 2.5]]),
                        np.array([[[1.0, -0.8, 0.0], [1.4, -0.5, 1.0]]]))
    elsewhere = Capture("corridor", walked_back(6, seed=2, scene=corridor))
    relocalization_map = continuation.relocalization_map(saved)
    refused = r"capture corridor: not localized in the map within its first 3 frames, so not continued"
    with pytest.raises(DepthError, match=refused):
        continuation.localize_start(relocalization_map, elsewhere, saved.mapper_config().preprocess, within=3)


class _Scripted:
    """A stand-in for Relocalizer: answers from a script of statuses, one a call, shared across instances."""

    script: ClassVar[list[str]] = []

    def __init__(self, _map: object) -> None:
        pass

    def localize(self, points: np.ndarray) -> LocalizedFrame:
        status = self.script.pop(0)
        pose = np.eye(4) if status in ("global", "tracked") else None
        return LocalizedFrame(pose, status, 0.9 if pose is not None else 0.0, reason="" if pose is not None else "no")


@pytest.mark.parametrize(("script", "frame"), [(["global", "tracked"], 0),
                                               (["not localized", "global", "lost", "global", "tracked"], 2)])
def test_a_fix_counts_once_the_next_frame_tracks_from_it(monkeypatch: pytest.MonkeyPatch, second: list[DepthFrame],
                                                         script: list[str], frame: int) -> None:  # fmt: skip
    monkeypatch.setattr(continuation, "Relocalizer", _Scripted)
    monkeypatch.setattr(_Scripted, "script", list(script))
    start = continuation.localize_start(None, Capture("second", second), MapperConfig().preprocess)  # type: ignore[arg-type]
    assert start.frame == frame and _Scripted.script == []
    if frame:
        assert start.not_localized == ("frame 0: no", "frame 1: found (inliers 0.90) but frame 2 did not track from "
                                       "there (no)")  # fmt: skip


def test_a_fix_the_next_frame_does_not_follow_is_refused(monkeypatch: pytest.MonkeyPatch,
                                                         second: list[DepthFrame]) -> None:  # fmt: skip
    monkeypatch.setattr(continuation, "Relocalizer", _Scripted)
    monkeypatch.setattr(_Scripted, "script", ["global", "lost", "global", "lost"])
    with pytest.raises(DepthError, match=r"first 2 frames, so not continued \(frame 1: found .* did not track"):
        continuation.localize_start(None, Capture("second", second), MapperConfig().preprocess,  # type: ignore[arg-type]
                                    within=2)


def test_a_continuing_mapper_skips_empty_frames_before_its_first(first: tuple[SavedMap3D, np.ndarray],
                                                                 second: list[DepthFrame],
                                                                 start: continuation.SessionStart) -> None:
    frames = second[start.frame : start.frame + 3]
    blank = dataclasses.replace(frames[0], depth=np.zeros_like(frames[0].depth), stamp=frames[0].stamp - 0.01)
    mapper = Mapper3D.continuing(first[0], start.T_map_camera)
    np.testing.assert_array_equal(mapper.add_frame(blank), start.T_map_camera)  # too few points: not recorded
    for frame in frames:
        mapper.add_frame(frame)
    assert len(mapper.trajectory()) == 3 and mapper.stats().skipped_frames == 1
