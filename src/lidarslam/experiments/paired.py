"""Paired comparisons of methods run on the same benchmark pairs (:class:`~.bench2d.MatchBenchResult`).

Medians of two methods' errors differ from run to run by more than their difference on real logs; these
functions say whether a difference is one the pairs can tell: a percentile bootstrap that resamples the
pairs (both methods together, so the pairing is kept), and the share of pairs that the reference itself
gets wrong (every method agrees with the others and all miss the reference).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import EvalError
from lidarslam.experiments.bench2d import MatchBenchResult, PairRecord


@dataclass(frozen=True)
class MedianGap:
    """median(a) − median(b) of the translation errors (m), its 95 % bootstrap interval, and the share of
    pairs on which ``a`` is the closer of the two. ``tie``: the interval holds zero."""

    gap_m: float
    low_m: float
    high_m: float
    a_closer: float

    @property
    def tie(self) -> bool:
        return self.low_m <= 0.0 <= self.high_m


def translation_errors(result: MatchBenchResult, method: str) -> NDArray[np.float64]:
    """``method``'s translation errors (m) in the benchmark's pair order (inf where there is none)."""
    by_pair = {(r.ref_index, r.cur_index): r.trans_err_m for r in result.records if r.method == method}
    if not by_pair:
        raise EvalError(f"no records of method {method!r} in this benchmark")
    errors = [by_pair.get(p) for p in result.pair_indices]
    return np.array([math.inf if e is None else e for e in errors], dtype=np.float64)


def median_gap(
    result: MatchBenchResult, a: str, b: str, *, resamples: int = 4000, seed: int = 0, level: float = 0.95
) -> MedianGap:
    """How far ``a``'s median translation error is above ``b``'s, with a paired percentile bootstrap."""
    ea, eb = translation_errors(result, a), translation_errors(result, b)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, ea.size, size=(resamples, ea.size))
    gaps = np.median(ea[idx], axis=1) - np.median(eb[idx], axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(gaps, [tail, 100.0 - tail])
    return MedianGap(float(np.median(ea) - np.median(eb)), float(low), float(high), float(np.mean(ea < eb)))


def reference_limited_share(
    result: MatchBenchResult, methods: Sequence[str], *, agree_m: float = 0.01, agree_deg: float = 0.2
) -> float:
    """Share of pairs where all ``methods`` agree with each other to ``agree_m`` / ``agree_deg`` and every
    one of them fails the success test: a lower bound of the pairs the reference's own error fails."""
    by_pair: dict[tuple[int, int], list[PairRecord]] = {}
    for r in result.records:
        if r.method in methods:
            by_pair.setdefault((r.ref_index, r.cur_index), []).append(r)
    limited = 0
    for records in by_pair.values():
        first = records[0].T_est.inverse()
        agree = all(
            (d := first @ r.T_est).translation_norm < agree_m and abs(math.degrees(d.theta)) < agree_deg
            for r in records[1:]
        )
        limited += agree and not any(r.success for r in records)
    return limited / len(by_pair) if by_pair else math.nan
