"""Where loop closure searches: radii from the distance along the pose graph (slam2d/loop_closure.py)."""

from __future__ import annotations

import numpy as np
import pytest

from lidarslam.geometry import SE2
from lidarslam.slam2d.config import LoopClosureConfig
from lidarslam.slam2d.graph import Edge
from lidarslam.slam2d.loop_closure import LoopCloser, travel_between

STEP_INFO = np.diag([1e4, 1e4, 1e5])


def _chain(n: int, step_m: float = 1.0) -> list[Edge]:
    return [Edge(k - 1, k, SE2(step_m, 0.0, 0.0), STEP_INFO) for k in range(1, n)]


def test_travel_counts_steps_and_takes_a_closure_that_fixes_the_position_as_a_shortcut() -> None:
    edges = [*_chain(10), Edge(0, 9, SE2(), STEP_INFO, "odometry")]  # an odometry edge is no shortcut
    assert travel_between(edges, 10, 9) == pytest.approx(np.arange(9.0, -1.0, -1.0))
    closure = Edge(2, 8, SE2(), STEP_INFO * 10, "loop", 1.345)
    travel = travel_between([*edges, closure], 10, 9)
    assert travel[8] == pytest.approx(1.0) and travel[2] == pytest.approx(1.0, abs=1e-6)
    assert travel[0] == pytest.approx(3.0, abs=1e-6)  # back across the closure, not 9 m along the chain
    corridor = Edge(2, 8, SE2(), np.diag([1.0 / 5.0**2, 1e4, 1e5]), "loop", 1.345)  # free along x
    assert travel_between([*edges, corridor], 10, 9)[0] == pytest.approx(9.0)


def test_a_keyframe_out_of_reach_along_the_graph_is_infinitely_far() -> None:
    travel = travel_between(_chain(5), 8, 4)  # keyframes 5-7: no edge reaches them
    assert np.isinf(travel[5:]).all() and travel[0] == pytest.approx(4.0)
    assert travel_between([], 3, 1).tolist() == [np.inf, 0.0, np.inf]


def test_a_place_far_along_the_graph_is_searched_wide_a_near_one_narrowly() -> None:
    cfg = LoopClosureConfig()
    closer = LoopCloser(cfg)
    # Keyframe 0 is estimated 4 m from the current keyframe 60 (the others far away), 10 m from it along the graph
    # (a closure from 59 to 1): its radius 1 + 0.1 x 10 = 2 m.
    poses = [SE2(4.0, 0.0, 0.0), *[SE2(100.0 + k, 50.0, 0.0) for k in range(1, 60)], SE2()]
    chain = _chain(61, 5.0)
    shortcut = Edge(1, 59, SE2(), STEP_INFO * 10, "loop", 1.345)
    assert closer.candidates(poses, 60, [*chain, shortcut]) == []
    # Without that closure keyframe 0 lies 155 m back along the graph: however recently a loop closed elsewhere
    # (keyframes 30 and 59), it is searched at the widest radius.
    elsewhere = Edge(30, 59, SE2(), STEP_INFO * 10, "loop", 1.345)
    assert closer.candidates(poses, 60, [*chain, elsewhere]) == [(0, pytest.approx(155.0))]
    assert closer.search_radius_m(155.0) == cfg.max_radius_m
    assert closer.window_rad(0.0) == cfg.base_window_rad
