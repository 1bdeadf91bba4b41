"""The matching benchmark and the trapezoid experiment on small simulated runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.errors import EvalError, MatchError
from lidarslam.experiments.bench2d import MatchBenchConfig, pair_indices, relation_pairs, run_match_benchmark
from lidarslam.experiments.pairs import perturbed, reference_relative
from lidarslam.experiments.trapezoid import TrapezoidConfig, run_trapezoid
from lidarslam.geometry import SE2
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.types import LaserScan


@pytest.fixture(scope="module")
def office_scans() -> list[LaserScan]:
    return simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(7), np.random.default_rng(3))


def oracle(scans: list[LaserScan]):  # type: ignore[no-untyped-def]
    """A perfect matcher: returns the true T_ref_cur, found by the scans' stamps."""
    by_stamp = {s.stamp: k for k, s in enumerate(scans)}

    def run(ref: LaserScan, cur: LaserScan, initial: SE2) -> SE2:
        return reference_relative(scans, by_stamp[ref.stamp], by_stamp[cur.stamp], "ground_truth")

    return run


def keep_initial(ref: LaserScan, cur: LaserScan, initial: SE2) -> SE2:
    return initial


def always_fails(ref: LaserScan, cur: LaserScan, initial: SE2) -> SE2:
    raise MatchError("no features")


def test_pairs_and_perturbation() -> None:
    assert pair_indices(5, MatchBenchConfig(pairs=None)) == [(0, 1), (1, 2), (2, 3), (3, 4)]
    assert pair_indices(10, MatchBenchConfig(pairs=2, start=1, stride=3)) == [(1, 4), (4, 7)]
    with pytest.raises(EvalError):
        pair_indices(1, MatchBenchConfig())
    rng = np.random.default_rng(0)
    T = SE2(1.0, 2.0, 0.5)
    offsets = [T.inverse() @ perturbed(T, rng, 0.1, 5.0) for _ in range(200)]
    assert max(abs(o.x) for o in offsets) <= 0.1 and max(abs(o.y) for o in offsets) <= 0.1
    assert max(abs(math.degrees(o.theta)) for o in offsets) <= 5.0 + 1e-9
    assert max(abs(o.x) for o in offsets) > 0.08  # uniform over the whole box, not a tiny one


def test_benchmark_rows_tell_good_from_bad(office_scans: list[LaserScan]) -> None:
    cfg = MatchBenchConfig(methods=(), pairs=4, noise_xy_m=0.1, noise_theta_deg=5.0, seed=1)
    matchers = {"oracle": oracle(office_scans), "initial": keep_initial, "broken": always_fails}
    res = run_match_benchmark(office_scans, reference="ground_truth", config=cfg, matchers=matchers)
    assert res.pair_indices == ((0, 1), (1, 2), (2, 3), (3, 4))
    good, init, broken = res.summary("oracle"), res.summary("initial"), res.summary("broken")
    keys = {"method", "pairs", "median_trans_err_m", "p90_trans_err_m", "median_rot_err_deg", "success_rate",
            "feature_err_mean_m", "feature_err_max_m", "median_ms", "p90_ms"}  # fmt: skip
    assert keys <= set(good.as_dict())
    assert good.pairs == 4 and good.success_rate == 1.0 and good.median_trans_err_m == pytest.approx(0.0, abs=1e-9)
    assert init.success_rate is not None and init.success_rate < 0.5
    assert init.feature_err_mean_m > 2 * good.feature_err_mean_m
    assert broken.failures == 4 and broken.success_rate == 0.0
    assert good.median_ms >= 0.0
    # every method saw the same initial guesses
    inits = {m: [r.T_initial for r in res.records if r.method == m] for m in matchers}
    assert inits["oracle"] == inits["initial"] == inits["broken"]


def test_odometry_reference_has_no_pose_error(office_scans: list[LaserScan]) -> None:
    done: list[int] = []
    res = run_match_benchmark(
        office_scans, reference="odometry", config=MatchBenchConfig(methods=(), pairs=3),
        matchers={"initial": keep_initial}, progress=done.append,
    )  # fmt: skip
    row = res.summary("initial")
    assert row.median_trans_err_m is None and row.success_rate is None and row.reference == "odometry"
    assert math.isfinite(row.feature_err_mean_m)
    assert done == [1, 2, 3]


def test_trapezoid_experiment_floor_and_a_bad_method() -> None:
    cfg = TrapezoidConfig(methods=(), noise_xy_m=0.05, noise_theta_deg=2.0)
    res = run_trapezoid(seed=2, config=cfg, matchers={"initial": keep_initial})
    rows = {r.method: r for r in res.rows}
    assert set(rows) == {"ground_truth", "initial"}
    assert len(res.scans) == 10
    assert rows["ground_truth"].measured_edges == 10
    assert rows["ground_truth"].mean_rel_err < 0.01  # only the sensor's noise
    assert rows["initial"].mean_rel_err > 2 * rows["ground_truth"].mean_rel_err
    assert np.allclose(res.true_lengths_m, worlds.trapezoid_platform().edge_lengths)
    d = rows["initial"].as_dict()
    assert {"method", "mean_rel_err", "max_rel_err"} <= set(d)


def test_relation_pairs_give_the_reference(office_scans: list[LaserScan]) -> None:
    from lidarslam.eval.relations import Relations

    stamps = np.array([s.stamp for s in office_scans])
    # relations between scans 0->2 and 3->4 (true base poses), one far apart (a loop closure), one unmatched
    rel = [(0, 2), (3, 4), (0, 6)]
    T = [office_scans[i].pose.between(office_scans[j].pose) for i, j in rel]  # type: ignore[union-attr]
    t1 = np.array([stamps[i] for i, _ in rel] + [99.0])
    t2 = np.array([stamps[j] for _, j in rel] + [99.1])
    relations = Relations(t1, t2, [*T, SE2.identity()])
    pairs = relation_pairs(office_scans, relations, max_span_s=0.1)
    assert [(i, j) for i, j, _ in pairs] == [(0, 2), (3, 4)]
    res = run_match_benchmark(office_scans, reference="relations", config=MatchBenchConfig(methods=()),
                              matchers={"oracle": oracle(office_scans)}, reference_pairs=pairs)  # fmt: skip
    row = res.summary("oracle")
    assert row.pairs == 2 and row.success_rate == 1.0 and row.reference == "relations"


def test_repeats_time_every_method_again_and_keep_the_first_estimate(office_scans: list[LaserScan]) -> None:
    calls: list[int] = []

    def counting(ref: LaserScan, cur: LaserScan, initial: SE2) -> SE2:
        calls.append(1)
        return initial @ SE2(0.001 * len(calls), 0.0, 0.0)  # a different answer on every call

    cfg = MatchBenchConfig(methods=(), pairs=2, repeats=3, warmup=False)
    res = run_match_benchmark(office_scans, reference="ground_truth", config=cfg, matchers={"c": counting})
    assert len(calls) == 6
    first = next(r for r in res.records if r.method == "c")
    assert first.T_est.x == pytest.approx((first.T_initial @ SE2(0.001, 0.0, 0.0)).x)
    with pytest.raises(EvalError):
        MatchBenchConfig(repeats=0)


def test_no_reference_starts_from_identity(office_scans: list[LaserScan]) -> None:
    cfg = MatchBenchConfig(methods=(), pairs=2, noise_xy_m=0.0, noise_theta_deg=0.0)
    res = run_match_benchmark(office_scans, reference="none", config=cfg, matchers={"initial": keep_initial})
    assert all(r.T_initial == SE2.identity() and r.trans_err_m is None for r in res.records)
    assert res.summary("initial").success_rate is None
