"""Is the feature matcher's pose error really behind the best baseline's? A paired bootstrap per dataset.

    .venv/bin/python benchmarks/ties_match2d.py [--pairs 200] [--sim-pairs 100] [--resamples 4000]

The same pairs, initial guesses and seeds as benchmarks/bench_match2d.py (its logs and settings), only the
project's own methods (features, icp, plicp, csm). Per dataset: each method's median translation error, the
difference "features − best baseline" of the medians, and its 95 % interval from resampling the pairs with
replacement (the same resample for both methods, so the pairing is kept); also how often features is the more
accurate of the two on a pair. An interval that contains zero means the data cannot tell the two apart.
Last column: the pairs where all four methods agree with each other to 1 cm / 0.2° and all of them miss the
reference by more than the success test's 5 cm / 1°: what the reference's own error takes off any success rate.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_match2d import DATA, REAL_LOGS, SIM_LOGS, load_real
from lidarslam.eval.bench2d import (
    MatchBenchConfig,
    MatchBenchResult,
    PairRecord,
    relation_pairs,
    run_match_benchmark,
    simulated_log,
)
from lidarslam.eval.relations import read_relations

BASELINES = ("icp", "plicp", "csm")


def errors_by_pair(result: MatchBenchResult, method: str) -> np.ndarray:
    """Translation errors (m) of ``method`` in the benchmark's pair order (inf where it failed)."""
    by_pair = {(r.ref_index, r.cur_index): r.trans_err_m for r in result.records if r.method == method}
    return np.array([np.inf if by_pair[p] is None else by_pair[p] for p in result.pair_indices], dtype=float)


def reference_limited(result: MatchBenchResult, methods: tuple[str, ...]) -> float:
    """Share of pairs where every method fails the success test while all agree to 1 cm / 0.2°."""
    by_pair: dict[tuple[int, int], list[PairRecord]] = {}
    for r in result.records:
        if r.method in methods:
            by_pair.setdefault((r.ref_index, r.cur_index), []).append(r)
    count = 0
    for records in by_pair.values():
        first = records[0].T_est
        agree = all(
            (d := first.inverse() @ r.T_est).translation_norm < 0.01 and abs(math.degrees(d.theta)) < 0.2
            for r in records[1:]
        )
        count += agree and not any(r.success for r in records)
    return count / len(by_pair)


def paired_median_gap(a: np.ndarray, b: np.ndarray, resamples: int, seed: int = 0) -> tuple[float, float, float]:
    """median(a) − median(b) and its 95 % percentile-bootstrap interval over pairs resampled together."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, a.size, size=(resamples, a.size))
    gaps = np.median(a[idx], axis=1) - np.median(b[idx], axis=1)
    lo, hi = np.percentile(gaps, [2.5, 97.5])
    return float(np.median(a) - np.median(b)), float(lo), float(hi)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--sim-pairs", type=int, default=100)
    ap.add_argument("--resamples", type=int, default=4000)
    args = ap.parse_args()
    methods = ("features", *BASELINES)
    runs: list[tuple[str, MatchBenchResult]] = []
    for label, rel, ref in REAL_LOGS:
        if ref not in ("corrected", "relations"):
            continue
        scans = load_real(rel)
        if scans is None:
            print(f"skipped {label}: {DATA / rel} is absent", file=sys.stderr)
            continue
        pairs = (
            relation_pairs(scans, read_relations((DATA / rel).with_suffix(".relations")))
            if ref == "relations"
            else None
        )
        cfg = MatchBenchConfig(methods=methods, pairs=min(args.pairs, len(scans) - 1), seed=0)
        runs.append((label, run_match_benchmark(scans, reference=ref, config=cfg, reference_pairs=pairs)))
    for label, spec in SIM_LOGS:
        scans = simulated_log(spec, count=args.sim_pairs + 1, seed=1)
        cfg = MatchBenchConfig(methods=methods, pairs=args.sim_pairs, seed=1)
        runs.append((label, run_match_benchmark(scans, reference="ground_truth", config=cfg)))
    header = ("dataset", "features median (cm)", "best baseline median (cm)", "features − best (cm)",
              "95 % interval (cm)", "pairs where features is closer", "pairs the reference's error fails")  # fmt: skip
    print("| " + " | ".join(header) + " |\n|---|" + "---:|" * (len(header) - 1))
    for label, result in runs:
        feats = errors_by_pair(result, "features")
        best = min(BASELINES, key=lambda m: float(np.median(errors_by_pair(result, m))))
        base = errors_by_pair(result, best)
        gap, lo, hi = paired_median_gap(feats, base, args.resamples)
        cells = (label, f"{100 * np.median(feats):.2f}", f"{100 * np.median(base):.2f} ({best})", f"{100 * gap:+.2f}",
                 f"[{100 * lo:+.2f}, {100 * hi:+.2f}]", f"{100 * np.mean(feats < base):.0f} %",
                 f"{100 * reference_limited(result, methods):.1f} %")  # fmt: skip
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
