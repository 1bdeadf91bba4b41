"""The keyframe pose graph: GTSAM optimisation, robust loop edges, chi2, pickling."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from lidarslam.geometry import SE2
from lidarslam.slam2d.graph import Edge, PoseGraph, edge_error, information_from_covariance

INFO = np.diag([1e4, 1e4, 1e5])


def _square(rng: np.random.Generator) -> tuple[list[SE2], PoseGraph]:
    """A 4 m square walked in 16 steps, sequential edges with drift, one loop edge back to the start."""
    truth = []
    pose = SE2()
    for k in range(16):
        truth.append(pose)
        pose = pose @ (SE2(1.0, 0.0, math.pi / 2) if k % 4 == 3 else SE2(1.0, 0.0, 0.0))
    graph = PoseGraph()
    est = SE2()
    for k, T in enumerate(truth):
        if k > 0:
            step = truth[k - 1].between(T) @ SE2(0.0, 0.0, float(rng.normal(0.0, 0.02)))
            est = est @ step
        graph.add_node(est if k else SE2())
        if k > 0:
            graph.add_edge(Edge(k - 1, k, graph.poses[k - 1].between(graph.poses[k]), INFO))
    return truth, graph


def test_loop_edge_pulls_the_drifted_chain_back() -> None:
    truth, graph = _square(np.random.default_rng(0))
    before = graph.poses[-1].between(truth[-1]).translation_norm
    graph.add_edge(Edge(15, 0, truth[15].between(truth[0]), INFO * 10, "loop", 1.345))
    graph.optimize()
    after = graph.poses[-1].between(truth[-1]).translation_norm
    assert before > 0.1
    assert after < 0.25 * before
    assert graph.optimizations == 1


def test_robust_kernel_limits_a_wrong_closure_and_chi2_flags_it() -> None:
    truth, graph = _square(np.random.default_rng(1))
    good = Edge(15, 0, truth[15].between(truth[0]), INFO, "loop", 1.345)
    wrong = Edge(8, 0, truth[8].between(truth[0]) @ SE2(1.5, -0.8, 0.4), INFO, "loop", 1.345)
    graph.add_edge(good)
    graph.add_edge(wrong)
    graph.optimize()
    assert graph.chi2(wrong) > 100.0 * graph.chi2(good)
    graph.remove_edge(wrong)
    assert wrong not in graph.edges and good in graph.edges


def test_edge_error_is_zero_at_the_measurement_and_graph_pickles() -> None:
    a, b = SE2(1.0, 2.0, 0.3), SE2(-1.0, 0.5, -2.0)
    e = Edge(0, 1, a.between(b), INFO)
    assert np.allclose(edge_error(a, b, e), 0.0, atol=1e-12)
    graph = PoseGraph([a, b], [e])
    copy = pickle.loads(pickle.dumps(graph))
    copy.optimize()
    graph.optimize()
    assert copy.poses == graph.poses


def test_information_floor_bounds_an_overconfident_covariance() -> None:
    info = information_from_covariance(np.zeros((3, 3)), 0.01, 0.001)
    assert np.allclose(info, np.diag([1e4, 1e4, 1e6]))


def test_chi2_many_agrees_with_chi2_edge_by_edge() -> None:
    rng = np.random.default_rng(0)
    graph = PoseGraph()
    for _ in range(30):
        graph.add_node(SE2(*rng.normal(0.0, 3.0, 2), rng.uniform(-3.1, 3.1)))
    edges = []
    for _ in range(100):
        i, j = (int(v) for v in rng.choice(30, 2, replace=False))
        A = rng.normal(size=(3, 3))
        edges.append(Edge(i, j, SE2(*rng.normal(0.0, 2.0, 2), rng.uniform(-3.1, 3.1)), A @ A.T + np.eye(3)))
    batch = graph.chi2_many(edges)
    one_by_one = np.array([graph.chi2(e) for e in edges])
    assert np.allclose(batch, one_by_one, rtol=1e-12, atol=1e-12)
    assert graph.chi2_many([]).shape == (0,)


def test_only_a_closure_that_fixes_the_position_shortens_the_loop_search_s_travel() -> None:
    from lidarslam.slam2d import Slam2D
    from lidarslam.slam2d.loop_closure import travel_between

    truth = _square(np.random.default_rng(0))[0]
    corridor = np.diag([1.0 / 5.0**2, 1e4, 1e5])  # free along x (a corridor closure's 5 m), fixed across and in heading
    for information, shortcut in ((corridor, False), (INFO * 10, True)):
        slam = Slam2D()
        for k, T in enumerate(truth):  # a consistent chain: the closure passes the graph's tests
            slam.graph.add_node(T)
            if k > 0:
                slam.graph.add_edge(Edge(k - 1, k, truth[k - 1].between(T), INFO))
        slam._optimize_with([Edge(15, 0, truth[15].between(truth[0]), information, "loop", 1.345)])
        assert slam.metrics.closures_accepted == 1
        travel = travel_between(slam.graph.edges, len(truth), 15)
        # 15 steps of 1 m back along the chain, or none across the closure (and 2 m to keyframe 2 through it)
        assert travel[0] == pytest.approx(1e-9 if shortcut else 15.0, abs=1e-6)
        assert travel[2] == pytest.approx(2.0 if shortcut else 13.0, abs=1e-6)
