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
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_match2d import DATA, REAL_LOGS, SIM_LOGS, load_real
from lidarslam.eval.relations import read_relations
from lidarslam.experiments.bench2d import (
    MatchBenchConfig,
    MatchBenchResult,
    relation_pairs,
    run_match_benchmark,
    simulated_log,
)
from lidarslam.experiments.paired import median_gap, reference_limited_share, translation_errors

BASELINES = ("icp", "plicp", "csm")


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
        best = min(BASELINES, key=lambda m: float(np.median(translation_errors(result, m))))
        gap = median_gap(result, "features", best, resamples=args.resamples)
        cells = (label, f"{100 * np.median(translation_errors(result, 'features')):.2f}",
                 f"{100 * np.median(translation_errors(result, best)):.2f} ({best})", f"{100 * gap.gap_m:+.2f}",
                 f"[{100 * gap.low_m:+.2f}, {100 * gap.high_m:+.2f}]", f"{100 * gap.a_closer:.0f} %",
                 f"{100 * reference_limited_share(result, methods):.1f} %")  # fmt: skip
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
