"""Paired comparisons of benchmark methods: a bootstrap that tells real gaps from ties, and the pairs the
reference itself gets wrong."""

from __future__ import annotations

import numpy as np
import pytest

from lidarslam.errors import EvalError
from lidarslam.experiments.bench2d import MatchBenchConfig, run_match_benchmark, simulated_log
from lidarslam.experiments.paired import median_gap, reference_limited_share, translation_errors
from lidarslam.geometry import SE2


@pytest.fixture(scope="module")
def scans():
    return simulated_log("sim:office:sick", count=31, seed=3)


def _offset_matcher(dx: float, jitter: float = 0.0, seed: int = 0):
    """A matcher that answers the truth moved by ``dx`` (m) along x plus seeded jitter: its errors are known."""
    rng = np.random.default_rng(seed)
    truths: dict[int, SE2] = {}

    def fn(ref, cur, initial):
        T = truths[id(cur)]
        return T @ SE2(dx + rng.uniform(-jitter, jitter), 0.0, 0.0)

    return fn, truths


def _run(scans, matchers):
    from lidarslam.experiments.pairs import reference_relative

    # every matcher knows the true relative pose of each pair it is given (keyed by the current scan)
    for i in range(len(scans) - 1):
        T = reference_relative(scans, i, i + 1, "ground_truth")
        for _, truths in matchers.values():
            truths[id(scans[i + 1])] = T
    cfg = MatchBenchConfig(methods=(), pairs=len(scans) - 1, warmup=False)
    return run_match_benchmark(scans, reference="ground_truth", config=cfg,
                               matchers={k: fn for k, (fn, _) in matchers.items()})  # fmt: skip


def test_a_real_gap_is_not_a_tie_and_equal_methods_are(scans) -> None:
    result = _run(scans, {"exact": _offset_matcher(0.0), "off3cm": _offset_matcher(0.03, 0.002, seed=1),
                          "off3cm_b": _offset_matcher(0.03, 0.002, seed=2)})  # fmt: skip
    assert np.allclose(translation_errors(result, "exact"), 0.0, atol=1e-9)
    gap = median_gap(result, "off3cm", "exact", resamples=500)
    assert gap.gap_m == pytest.approx(0.03, abs=0.003)
    assert not gap.tie and gap.low_m > 0.02 and gap.a_closer == 0.0
    same = median_gap(result, "off3cm", "off3cm_b", resamples=500)
    assert same.tie and abs(same.gap_m) < 0.002


def test_reference_limited_share_counts_agreeing_failures(scans) -> None:
    # two methods agreeing 8 cm away from the reference: every pair fails, all agree -> the reference "is wrong"
    both_off = _run(scans, {"a": _offset_matcher(0.08), "b": _offset_matcher(0.08)})
    assert reference_limited_share(both_off, ["a", "b"]) == 1.0
    # one of them right: nothing is the reference's fault
    one_right = _run(scans, {"a": _offset_matcher(0.08), "b": _offset_matcher(0.0)})
    assert reference_limited_share(one_right, ["a", "b"]) == 0.0


def test_unknown_method_is_an_error(scans) -> None:
    result = _run(scans, {"exact": _offset_matcher(0.0)})
    with pytest.raises(EvalError, match="no records of method 'nope'"):
        translation_errors(result, "nope")
