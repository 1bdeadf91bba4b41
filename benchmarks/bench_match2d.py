"""Reproduce the seed's 2D scan-matching experiments and check the issue's goals.

    .venv/bin/python benchmarks/bench_match2d.py            # full run, rewrites '## 2D scan matching'
    .venv/bin/python benchmarks/bench_match2d.py --quick    # a short run, prints only
    .venv/bin/python benchmarks/bench_match2d.py --logs aces,fhw --no-write   # only these real logs, prints

(1) one pair and ten consecutive pairs of a real log, per method (the seed's scans 61/62 and 61..71);
(2) up to N consecutive pairs of every real log in ../shared/data/lidar2d (every radish-corrected log, the
    other CARMEN logs, a URG .dat and a ROS1 bag), and of simulated
    offices seen by a SICK LMS, a Hokuyo URG and an RPLIDAR A2, from initial guesses off by up to
    +-10 cm per axis and +-5 deg; pose error only where a reference better than odometry exists;
(3) the trapezoid platform (ten simulated RPLIDAR A2 scans, nine aligned to the first).
The peer libraries (benchmarks/peers2d.py) run in the same process on the same pairs and guesses.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from docsections import replace_section  # noqa: E402
from lidarslam.errors import MatchError  # noqa: E402
from lidarslam.eval.relations import read_relations  # noqa: E402
from lidarslam.experiments.bench2d import (  # noqa: E402
    MatchBenchConfig,
    MatchBenchResult,
    relation_pairs,
    run_match_benchmark,
    simulated_log,
)
from lidarslam.experiments.multiview import MultiViewConfig  # noqa: E402
from lidarslam.experiments.paired import median_gap  # noqa: E402
from lidarslam.experiments.pairgraph import PoseGraphConfig  # noqa: E402
from lidarslam.experiments.pairs import METHODS, POSE_REFERENCES, ReferenceKind, ReferencePair  # noqa: E402
from lidarslam.experiments.trapezoid import TrapezoidConfig, TrapezoidResult, TrapezoidRow, run_trapezoid  # noqa: E402
from lidarslam.geometry import SE2  # noqa: E402
from lidarslam.io.registry import read_scans  # noqa: E402
from lidarslam.scan2d.matcher import MatchFn  # noqa: E402
from lidarslam.scan2d.result import MatchResult  # noqa: E402
from lidarslam.types.scan import LaserScan  # noqa: E402

DATA = (ROOT / ".." / "shared" / "data" / "lidar2d").resolve()
DOC = ROOT / "docs" / "BENCHMARKS.md"
RESULTS = ROOT / "benchmarks" / "results" / "match2d.json"
SECTION = "## 2D scan matching"
BASELINES = ("icp", "plicp", "csm")
#: each match is timed this many times and the fastest kept (set by --repeats)
REPEATS = 3

# (label, path under DATA, reference kind)
REAL_LOGS: tuple[tuple[str, str, ReferenceKind], ...] = (
    ("radish csail (corrected)", "radish-corrected/csail-corrected.log.gz", "corrected"),
    ("radish freiburg-101 (corrected)", "radish-corrected/freiburg-101-corrected.log.gz", "corrected"),
    ("radish orebro (corrected)", "radish-corrected/orebro-corrected.log.gz", "corrected"),
    ("radish edmonton (corrected)", "radish-corrected/edmonton-corrected.log.gz", "corrected"),
    ("radish aces (corrected)", "radish-corrected/aces-corrected.log.gz", "corrected"),
    ("radish fhw (corrected)", "radish-corrected/fhw-corrected.log.gz", "corrected"),
    ("radish intel (corrected)", "radish-corrected/intel-corrected.log.gz", "corrected"),
    ("radish freiburg-079 (corrected)", "radish-corrected/freiburg-079-corrected.log.gz", "corrected"),
    ("mit-csail (Freiburg relations)", "mit-csail/mit-csail.clf", "relations"),
    ("sick-laserazos (odometry only)", "sick-laserazos/laserazosSM3.log", "odometry"),
    ("hokuyo-urg-mines, URG-04LX 682 (wheel odometry only)", "hokuyo-urg-mines/exp1.dat", "odometry"),
    ("hokuyo-rosbag1, 681 beams (no poses: identity guess)", "hokuyo-rosbag1/demo.bag", "none"),
)
SIM_LOGS = (
    ("sim office, SICK LMS 361", "sim:office:sick"),
    ("sim office, Hokuyo URG 682", "sim:office:hokuyo"),
    ("sim office, RPLIDAR A2 800", "sim:office:rplidar"),
)


def peer_matchers() -> tuple[dict[str, MatchFn], list[str]]:
    """The peer libraries' matchers from benchmarks/peers2d.py, and notes on any that are unavailable."""
    try:
        import peers2d
    except ImportError as err:
        return {}, [f"benchmarks/peers2d.py not importable: {err}"]
    fns, notes = peers2d.available_peers()
    return {name: _guarded(name, fn) for name, fn in fns.items()}, notes


def _guarded(name: str, fn: MatchFn) -> MatchFn:
    """A peer that raises on a pair counts as a failure there (as our methods' MatchError does)."""

    def run(ref: LaserScan, cur: LaserScan, initial: SE2) -> SE2 | MatchResult:
        try:
            return fn(ref, cur, initial)
        except Exception as err:
            raise MatchError(f"peer {name}: {type(err).__name__}: {err}") from err

    return run


def fmt(v: float | None, scale: float = 1.0, digits: int = 2, unit: str = "") -> str:
    if v is None or not math.isfinite(v):
        return "–"
    return f"{v * scale:.{digits}f}{unit}"


def md_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = [
        "| " + " | ".join(headers) + " |",
        "|" + "|".join("---" if i == 0 else "---:" for i in range(len(headers))) + "|",
    ]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def summary_table(result: MatchBenchResult) -> str:
    feat = result.summary("features").median_ms if any(s.method == "features" for s in result.summaries) else None
    rows = []
    for s in result.summaries:
        ratio = "1.0×" if s.method == "features" else (fmt(s.median_ms / feat, 1, 1, "×") if feat else "–")
        rows.append(
            [
                s.method,
                str(s.pairs),
                fmt(s.median_trans_err_m, 100, 2),
                fmt(s.p90_trans_err_m, 100, 2),
                fmt(s.median_rot_err_deg, 1, 3),
                fmt(s.success_rate, 100, 1, " %"),
                fmt(s.feature_err_mean_m, 1000, 1),
                fmt(s.feature_err_max_m, 1000, 1),
                fmt(s.median_ms, 1, 2),
                fmt(s.p90_ms, 1, 2),
                ratio,
                str(s.failures),
            ]
        )
    return md_table(
        [
            "method",
            "pairs",
            "median t err (cm)",
            "p90 t err (cm)",
            "median θ err (°)",
            "success",
            "feature err mean (mm)",
            "feature err max (mm)",
            "median ms",
            "p90 ms",
            "ms ÷ features ms",
            "failures",
        ],
        rows,
    )


def load_real(rel: str) -> list[LaserScan] | None:
    path = DATA / rel
    return read_scans(path) if path.exists() else None


def run_bench(
    scans: Sequence[LaserScan],
    reference: ReferenceKind,
    pairs: int,
    peers: dict[str, MatchFn],
    start: int = 0,
    seed: int = 0,
    reference_pairs: Sequence[ReferencePair] | None = None,
) -> MatchBenchResult:
    cfg = MatchBenchConfig(
        methods=METHODS,
        pairs=min(pairs, len(scans) - 1 - start),
        start=start,
        noise_xy_m=0.1,
        noise_theta_deg=5.0,
        seed=seed,
        repeats=REPEATS,
    )
    return run_match_benchmark(scans, reference=reference, config=cfg, matchers=peers, reference_pairs=reference_pairs)


def unsolved_fraction(result: MatchBenchResult) -> float | None:
    """Share of pairs that no method (nor peer) gets within 5 cm / 1 deg of the reference: a floor set by the
    reference's own error or by pairs without enough overlap, which caps every method's success rate."""
    solved = solvable_pairs(result)
    return None if solved is None else 1.0 - len(solved) / len(result.pair_indices)


def solvable_pairs(result: MatchBenchResult) -> set[tuple[int, int]] | None:
    """The pairs that at least one method or peer gets within 5 cm / 1 deg of the reference."""
    if result.reference not in POSE_REFERENCES:
        return None
    return {(r.ref_index, r.cur_index) for r in result.records if r.success}


def success_on_solvable(result: MatchBenchResult, method: str) -> float | None:
    """A method's success rate over the pairs some method solves: what is left of the success test once
    pairs that only an error of the reference (or no overlap) makes unsolvable are set aside."""
    solved = solvable_pairs(result)
    if not solved:
        return None
    mine = [r for r in result.records if r.method == method and (r.ref_index, r.cur_index) in solved]
    return sum(bool(r.success) for r in mine) / len(mine)


def seed_pair_experiment(scans: Sequence[LaserScan], reference: ReferenceKind, peers: dict[str, MatchFn]) -> str:
    """The seed's figures: one pair (61, 62), then the ten pairs 61..71, per method."""
    one = run_bench(scans, reference, 1, peers, start=61)
    ten = run_bench(scans, reference, 10, peers, start=61)
    methods = [s.method for s in ten.summaries]
    rows = []
    for k, (i, j) in enumerate(ten.pair_indices):
        cells = [f"{i}→{j}"]
        for m in methods:
            r = [x for x in ten.records if x.method == m][k]
            cells.append(f"{fmt(r.feature_err_mean_m, 1000, 1)} / {fmt(r.trans_err_m, 100, 1)}")
        rows.append(cells)
    per_pair = md_table(["pair", *methods], rows)
    return (
        f"One pair (61→62):\n\n{summary_table(one)}\n\nTen consecutive pairs (61→62 … 70→71): mean feature "
        f"error (mm) / translation error (cm) of each pair\n\n{per_pair}\n\nTheir summary:\n\n{summary_table(ten)}"
    )


def floor_note(result: MatchBenchResult) -> str:
    u = unsolved_fraction(result)
    if u is None:
        return ""
    return f"\n\nPairs no method solves (within 5 cm / 1° of the reference): {100 * u:.1f} %. " + worst_pairs(result)


def worst_pairs(result: MatchBenchResult, n: int = 5) -> str:
    """The features matcher's worst pairs by translation error, each with the best other method there."""
    mine = sorted((r for r in result.records if r.method == "features"), key=lambda r: -(r.trans_err_m or 0.0))
    items = []
    for r in mine[:n]:
        if r.success:
            break
        others = [o for o in result.records if (o.ref_index, o.cur_index) == (r.ref_index, r.cur_index)
                  and o.method != "features"]  # fmt: skip
        best = min(others, key=lambda o: o.trans_err_m or math.inf) if others else None
        items.append(f"{r.ref_index}→{r.cur_index} {fmt(r.trans_err_m, 100, 1)} cm / {fmt(r.rot_err_deg, 1, 2)}°"
                     + (f" (best: {best.method} {fmt(best.trans_err_m, 100, 1)} cm)" if best else ""))  # fmt: skip
    return ("Features' worst pairs: " + "; ".join(items) + ".") if items else ""


def _trapezoid_tables(results: Sequence[TrapezoidResult], seeds: Sequence[int], refined: bool) -> tuple[str, str]:
    """The seed-0 table and the table over the seeds, of the pairwise rows or (``refined``) the refined
    ones (with the pairwise ``ground_truth`` row first: the floor of both)."""

    def rows_of(res: TrapezoidResult) -> list[TrapezoidRow]:
        return [res.rows[0], *res.refined] if refined else list(res.rows)

    first = results[0]
    t1 = md_table(
        ["method", "mean rel err", "worst rel err", "worst edge (m)", "edges", "median ms", "total ms"],
        [
            [r.method, fmt(r.mean_rel_err, 100, 2, " %"), fmt(r.max_rel_err, 100, 2, " %"),
             "–" if r.worst_edge < 0 else f"{first.true_lengths_m[r.worst_edge]:.3f}", str(r.measured_edges),
             fmt(r.median_ms, 1, 2), fmt(r.total_ms, 1, 1)]
            for r in rows_of(first)
        ],
    )  # fmt: skip
    agg = []
    for m in [r.method for r in rows_of(first)]:
        mine = [next(r for r in rows_of(res) if r.method == m) for res in results]
        means, worsts = [r.mean_rel_err for r in mine], [r.max_rel_err for r in mine]
        counts = [r.measured_edges for r in mine]
        agg.append([
            m, fmt(float(np.mean(means)), 100, 2, " %"), fmt(float(np.max(means)), 100, 2, " %"),
            fmt(float(np.mean(worsts)), 100, 2, " %"), fmt(float(np.max(worsts)), 100, 2, " %"),
            f"{min(counts)} ({sum(c < len(first.true_lengths_m) for c in counts)})",
            fmt(float(np.median([r.total_ms for r in mine])), 1, 1),
        ])  # fmt: skip
    t2 = md_table(
        ["method", "mean rel err (avg)", "mean rel err (worst seed)", "worst edge err (avg)",
         "worst edge err (worst seed)", "fewest edges measured (seeds short of all)", "total ms (median)"],
        agg,
    )  # fmt: skip
    return t1, t2


def trapezoid_section(
    seeds: Sequence[int], peers: dict[str, MatchFn], *, refine: PoseGraphConfig | MultiViewConfig | None = None
) -> tuple[str, list[TrapezoidResult]]:
    """The trapezoid tables: the issue's pairwise protocol, and with ``refine`` the refinement of the same
    alignments (pose graph or virtual scans) in a second pair of tables."""
    results = [run_trapezoid(s, TrapezoidConfig(refine=refine), matchers=peers) for s in seeds]
    first = results[0]
    t1, t2 = _trapezoid_tables(results, seeds, refined=False)
    lengths = ", ".join(f"{v:.3f}" for v in first.true_lengths_m)
    text = (
        f"True edge lengths (m): {lengths}.\n\nSeed {seeds[0]}:\n\n{t1}\n\nOver seeds {seeds[0]}–{seeds[-1]} "
        f"({len(seeds)} runs):\n\n{t2}"
    )
    if refine is not None:
        r1, r2 = _trapezoid_tables(results, seeds, refined=True)
        how = (
            "a pose graph (experiments/pairgraph.py): every pair of the ten scans that overlaps at the pairwise "
            f"estimates (≥ {100 * refine.min_overlap:.0f} % of the returns within "
            f"{100 * refine.overlap_gate_m:.0f} cm) "
            "matched by the same method from those estimates, then the SE(2) least squares over all those "
            "relative poses (GTSAM, each weighted by its matcher's covariance, Huber kernel), scan 0 fixed"
            if isinstance(refine, PoseGraphConfig)
            else f"experiments/multiview.py, {refine.rounds} Gauss-Seidel rounds: every scan k ≥ 1 re-aligned by the "
            "same "
            "method to a virtual scan of the other nine merged at their current poses, scan 0 fixed"
        )
        text += (
            "\n\n**Refined: all ten scans together** (not the issue's protocol: a second one beside it): the "
            f"same nine pairwise alignments, then {how}. `ground_truth` is the exact-pose floor as above; total "
            "ms includes the pairwise stage."
            f"\n\nSeed {seeds[0]}:\n\n{r1}\n\nOver seeds {seeds[0]}–{seeds[-1]} ({len(seeds)} runs):\n\n{r2}"
        )
    return text, results


def _mark(ok: bool, text: str) -> str:
    return f"{text} ✅" if ok else f"{text} ❌"


def goals(bench: dict[str, MatchBenchResult], trap: list[TrapezoidResult], peers: Sequence[str]) -> str:
    """One row per dataset: the issue's goals for the features matcher, ✅ met / ❌ missed."""
    headers = ["dataset", "features median ms (≤ 1)", *[f"{b} ÷ features (≥ 5×)" for b in BASELINES],
               "slowest-to-fastest peer ÷ features (> 1×)", "median t err vs best baseline (cm; ≈: tie, see (5))",
               "success (≥ 99 %)", "success on pairs some method solves"]  # fmt: skip
    rows = []
    for label, res in bench.items():
        f = res.summary("features")
        cells = [label, _mark(f.median_ms <= 1.0, f"{f.median_ms:.2f}")]
        for b in BASELINES:
            ratio = res.summary(b).median_ms / f.median_ms
            cells.append(_mark(ratio >= 5.0, f"{ratio:.1f}×"))
        peer_ratios = sorted((res.summary(p).median_ms / f.median_ms, p) for p in peers)
        cells.append(", ".join(_mark(r > 1.0, f"{p} {r:.1f}×") for r, p in peer_ratios) or "–")
        if res.reference in POSE_REFERENCES:
            best, who = min((res.summary(b).median_trans_err_m or math.inf, b) for b in BASELINES)
            mine = f.median_trans_err_m or math.inf
            text = f"{100 * mine:.2f} vs {100 * best:.2f} ({who})"
            gap = median_gap(res, "features", who)
            if mine > best and gap.tie:  # behind, but the pairs cannot tell the two apart: section (5)
                text += f" ≈ tie: gap 95 % [{100 * gap.low_m:+.2f}, {100 * gap.high_m:+.2f}]"
            cells.append(_mark(mine <= best or gap.tie, text))
            sr = f.success_rate or 0.0
            cells.append(_mark(sr >= 0.99, f"{100 * sr:.1f} %"))
            so = success_on_solvable(res, "features")
            cells.append("–" if so is None else _mark(so >= 0.99, f"{100 * so:.1f} %"))
        else:
            best_f, who = min((res.summary(b).feature_err_mean_m, b) for b in BASELINES)
            text = f"no reference; feature err {1000 * f.feature_err_mean_m:.1f} vs {1000 * best_f:.1f} mm ({who})"
            cells.append(_mark(f.feature_err_mean_m <= best_f, text))
            cells += ["–", "–"]
        rows.append(cells)
    if not trap:
        return md_table(headers, rows)
    fm = [next(r for r in t.rows if r.method == "features") for t in trap]
    mean = float(np.mean([r.mean_rel_err for r in fm]))
    worst = float(np.max([r.max_rel_err for r in fm]))
    floor = float(np.mean([next(r for r in t.rows if r.method == "ground_truth").mean_rel_err for t in trap]))
    floor_worst = float(np.max([next(r for r in t.rows if r.method == "ground_truth").max_rel_err for t in trap]))
    trap_line = (
        f"Trapezoid (features, {len(trap)} seeds): mean edge error {_mark(mean <= 0.005, f'{100 * mean:.2f} %')}"
        f" (goal ≤ 0.5 %), worst {_mark(worst <= 0.02, f'{100 * worst:.2f} %')} (goal ≤ 2 %); the scans merged "
        f"at their exact poses give {100 * floor:.2f} % mean, {100 * floor_worst:.2f} % worst."
    )
    refined = [next((r for r in t.refined if r.method == "features"), None) for t in trap]
    if all(r is not None for r in refined):
        r_mean = float(np.mean([r.mean_rel_err for r in refined if r is not None]))
        r_worst = float(np.max([r.max_rel_err for r in refined if r is not None]))
        trap_line += (  # the refinement the bench runs (main: a pose graph)
            f" That is the issue's pairwise protocol; refined with all ten scans beside it (a pose graph over "
            f"every overlapping pair, section (3)): mean {_mark(r_mean <= 0.005, f'{100 * r_mean:.2f} %')}"
            f", worst {_mark(r_worst <= 0.02, f'{100 * r_worst:.2f} %')}."
        )
    return md_table(headers, rows) + "\n\n" + trap_line


FIGURES = ROOT / "docs" / "figures"


def command_line(argv: Sequence[str]) -> str:
    """The command as run, ``nice -n N`` in front when the process ran niced."""
    niceness = os.nice(0)
    return " ".join([*(["nice", "-n", str(niceness)] if niceness > 0 else []),
                     ".venv/bin/python", "benchmarks/bench_match2d.py", *argv])  # fmt: skip


def write_results(path: Path, bench: dict[str, MatchBenchResult], command: str, stamp: str) -> None:
    """Every log's summary rows (the tables of section (2)) as JSON, for scripts."""
    data = {
        "command": command,
        "time": stamp,
        "logs": {
            label: {"reference": res.reference, "pairs": len(res.pair_indices),
                    "unsolved_fraction": unsolved_fraction(res),
                    "methods": [_json_safe(s.as_dict()) for s in res.summaries]}
            for label, res in bench.items()
        },
    }  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n", encoding="utf-8")


def _json_safe(row: dict[str, object]) -> dict[str, object]:
    """NaN and infinity (no pose error, no feature) as null."""
    return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in row.items()}


def write_figures(seed_log: Sequence[LaserScan] | None, bench: dict[str, MatchBenchResult],
                  trap: TrapezoidResult, folder: Path = FIGURES) -> str:  # fmt: skip
    """The seed-like figures under docs/figures; returns the markdown that shows them."""
    from lidarslam.scan2d.features import extract_features
    from lidarslam.scan2d.matcher import match
    from lidarslam.viz.plots2d import plot_benchmark, plot_match, plot_trapezoid

    lines = []
    if seed_log is not None:
        label, _, ref = REAL_LOGS[0]
        truth = run_bench(seed_log, ref, 1, {}, start=61).records[0].T_initial
        result = match(seed_log[61], seed_log[62], method="features", initial=truth)
        shown = replace(result, details={**result.details, "initial": truth})
        plot_match(seed_log[61], seed_log[62], shown, folder / "match2d_pair.png",
                   ref_features=extract_features(seed_log[61]), cur_features=extract_features(seed_log[62]),
                   title=f"{label}, scans 61 and 62: features matcher")  # fmt: skip
        lines.append("![features match, scans 61/62](figures/match2d_pair.png)")
        if label in bench:
            plot_benchmark(bench[label], folder / "match2d_bench.png", title=f"{label}: errors and time per method")
            lines.append("![benchmark box plots](figures/match2d_bench.png)")
    plot_trapezoid(trap, folder / "match2d_trapezoid.png")
    lines.append("![trapezoid: merged scans per method](figures/match2d_trapezoid.png)")
    return "\n\n" + "\n\n".join(lines)


def simulated_parts(
    sim_pairs: int,
    trapezoid_seeds: int,
    peers: dict[str, MatchFn],
    bench: dict[str, MatchBenchResult],
    parts: list[str],
    log: Callable[[str], None],
) -> list[TrapezoidResult]:
    """The simulated logs (into ``bench`` and ``parts``), the degenerate corridor and the trapezoid (into
    ``parts``); returns the trapezoid's runs."""
    for label, spec in SIM_LOGS:
        scans = simulated_log(spec, count=sim_pairs + 1, seed=1)
        log(f"{label}: {len(scans)} scans")
        res = run_bench(scans, "ground_truth", sim_pairs, peers, seed=1)
        bench[label] = res
        parts.append(
            f"#### {label}: {len(res.pair_indices)} pairs, exact reference\n\n{summary_table(res)}{floor_note(res)}"
        )
    # a degenerate scene (not part of the goals): parallel walls say nothing about motion along them
    scans = simulated_log("sim:corridor:sick", count=sim_pairs // 2 + 1, seed=1)
    log(f"sim corridor: {len(scans)} scans")
    res = run_bench(scans, "ground_truth", sim_pairs // 2, peers, seed=1)
    degenerate = sum(r.degenerate for r in res.records if r.method == "features")
    parts.append(
        f"#### sim corridor, SICK LMS 361 (degenerate along the corridor; not in the goals): "
        f"{len(res.pair_indices)} pairs\n\n{summary_table(res)}\n\nThe features matcher flagged "
        f"{degenerate} of {len(res.pair_indices)} pairs `degenerate=True`; no method can recover the motion along "
        "the corridor, so the errors there are the guess's offset."
    )
    log("trapezoid")
    text, trap = trapezoid_section(list(range(trapezoid_seeds)), peers, refine=PoseGraphConfig())
    parts.append(
        "### (3) The trapezoid platform\n\nTen simulated RPLIDAR A2 scans of the platform from random "
        "viewpoints around it (redrawn until every edge is seen), nine aligned to the first by each method "
        "from their true relative pose plus up to ±10 cm / ±5° (the seed does not say how it initialised "
        "them), merged; every edge measured as a surveyor of the real platform could (eval/segments.py): "
        "from its topology and a rough guess of its vertices (±5 cm), passes that assign the merged points "
        "to the edges of the previous pass's measured polygon (never the true one), robust total-least-squares "
        "lines weighing each return by 1/σ² of the sensor's noise at its range and incidence (grazing returns "
        "beyond 80° left out), intersected with their neighbours. `ground_truth` merges the scans at their "
        f"exact poses: the floor the sensor's 1 % range noise leaves.\n\n{text}"
    )
    return trap


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=200, help="pairs per real log (default 200)")
    ap.add_argument("--sim-pairs", type=int, default=100, help="pairs per simulated log (default 100)")
    ap.add_argument("--trapezoid-seeds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3, help="time each match N times, keep the fastest (default 3)")
    ap.add_argument("--quick", action="store_true", help="20 pairs, 2 trapezoid seeds, do not write the doc")
    ap.add_argument("--no-write", action="store_true", help="print the section instead of writing it")
    ap.add_argument("--doc", type=Path, default=DOC, help="the markdown file whose section is rewritten")
    ap.add_argument("--results", type=Path, default=None,
                    help=f"write the tables as JSON here (default {RESULTS.relative_to(ROOT)} when the doc is written)")
    ap.add_argument("--logs", default="",
                    help="only the real logs whose label holds one of these comma-separated words "
                    "(no simulated logs, no trapezoid; implies --no-write)")  # fmt: skip
    args = ap.parse_args(argv)
    argv_used = list(sys.argv[1:] if argv is None else argv)
    wanted = [w.strip() for w in args.logs.split(",") if w.strip()]
    if wanted:
        args.no_write = True
    if args.quick:
        args.pairs, args.sim_pairs, args.trapezoid_seeds, args.no_write, args.repeats = 20, 20, 2, True, 1
    global REPEATS
    REPEATS = args.repeats
    t_start = time.perf_counter()
    load_start = os.getloadavg()[0]
    peers, notes = peer_matchers()
    log: Callable[[str], None] = lambda msg: print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", file=sys.stderr)  # noqa: E731
    log(f"peers: {', '.join(peers) or 'none'} {'; '.join(notes)}")

    parts: list[str] = []
    bench: dict[str, MatchBenchResult] = {}
    first = None if wanted else load_real(REAL_LOGS[0][1])
    if first is not None:
        log("seed experiment (pairs 61..71)")
        parts.append(
            f"### (1) The seed's pair experiment on {REAL_LOGS[0][0]}\n\n"
            f"{seed_pair_experiment(first, REAL_LOGS[0][2], peers)}"
        )
    parts.append(
        f"### (2) Consecutive pairs, initial guess off by up to ±10 cm per axis and ±5°\n\n"
        f"Up to {args.pairs} pairs per real log, {args.sim_pairs} per simulated one. Pose errors only where "
        "the reference is better than odometry (simulation: exact; radish: SLAM-corrected, itself good to "
        "a few cm, so errors and the 5 cm / 1° success test there are against an imperfect reference)."
    )
    for label, rel, ref in REAL_LOGS:
        if wanted and not any(w in label for w in wanted):
            continue
        scans = load_real(rel)
        if scans is None:
            parts.append(f"#### {label}\n\nskipped: {DATA / rel} is absent")
            continue
        log(f"{label}: {len(scans)} scans")
        ref_pairs = None
        if ref == "relations":
            ref_pairs = relation_pairs(scans, read_relations((DATA / rel).with_suffix(".relations")))
        res = run_bench(scans, ref, args.pairs, peers, reference_pairs=ref_pairs)
        bench[label] = res
        parts.append(
            f"#### {label}: {scans[0].beam_count} beams, {len(res.pair_indices)} pairs, reference "
            f"{ref}\n\n{summary_table(res)}{floor_note(res)}"
        )
    trap: list[TrapezoidResult] = []
    if not wanted:
        trap = simulated_parts(args.sim_pairs, args.trapezoid_seeds, peers, bench, parts, log)
    figures = "" if args.no_write or not trap else write_figures(first, bench, trap[0], args.doc.parent / "figures")
    parts.insert(0, "### Goals of issue 2\n\n" + goals(bench, trap, list(peers)) + figures)
    elapsed = time.perf_counter() - t_start
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    header = (
        f"Command: `{command_line(argv_used)}` (pairs {args.pairs}, sim pairs "
        f"{args.sim_pairs}, trapezoid seeds {args.trapezoid_seeds}, repeats {args.repeats}); {stamp}, "
        f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, {elapsed:.0f} s, "
        f"load average {load_start:.1f} at the start and {os.getloadavg()[0]:.1f} at the end (other jobs share the "
        "2 cores). "
        "Times are per match with feature extraction of both scans included (the whole call; each match "
        "timed `repeats` times and the fastest kept, to filter out the load of other processes on this shared "
        "2-core machine), median and p90 over the pairs; all methods and peers in this one process on the "
        "same pairs and initial guesses. 'ms ÷ features ms' > 1 means the features matcher is that many "
        "times faster. Feature error: the seed's metric, computed identically for every method "
        "(eval/features.py); it associates the features of the project's own extractor, whose residuals the "
        "features matcher minimises, so it leans towards that method: where a reference exists, the pose "
        "error is the fair measure. Success: error < 5 cm and < 1°; 'success on pairs some method solves' sets "
        "aside the pairs that no method nor peer gets within those bounds (the reference's own error, or too "
        "little overlap). Peers: "
        + (", ".join(peers) or "none")
        + ("" if not notes else " (" + "; ".join(notes) + ")")
        + "."
    )
    body = header + "\n\n" + "\n\n".join(parts)
    results = args.results or (None if args.no_write else RESULTS)
    if results is not None:
        write_results(results, bench, command_line(argv_used), stamp)
        log(f"wrote {results}")
    if args.no_write:
        print(body)
    else:
        replace_section(args.doc, SECTION, body)
        log(f"wrote {args.doc}")
        print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
