"""``lidarslam match``, ``lidarslam bench match`` and ``lidarslam bench trapezoid``: thin shells over
:mod:`lidarslam.experiments.bench2d` and :func:`lidarslam.scan2d.matcher.match`.

LOG is a file any reader of :mod:`lidarslam.io.registry` understands, or a simulated log
``sim:WORLD[:SENSOR]`` (WORLD office, corridor or trapezoid; SENSOR sick, hokuyo or rplidar; see
:func:`lidarslam.experiments.bench2d.simulated_log`), whose poses are exact.

The reference poses (``--reference auto``): simulated logs have ground truth; a file whose name contains
``corrected`` (the radish logs) has SLAM-corrected poses; any other log only odometry, against which no pose
error is reported (only the feature error of Ren, Liu & He 2021 and the time); a log without any poses (``none``) starts
every pair from the identity plus the offset. ``bench match --relations FILE`` (found
automatically as ``LOG``'s sibling ``<stem>.relations``, e.g. mit-csail.relations) takes the pairs and their
reference relative poses from a Freiburg relations file instead of consecutive scans (local relations only,
at most 1 s apart).
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from lidarslam.cli.app import app, bench_app
from lidarslam.cli.kernels import prepare_kernels, say_on_stderr
from lidarslam.cli.tables import console, print_table
from lidarslam.errors import EvalError

if TYPE_CHECKING:  # the benchmarks pull in numba and scipy (a second or two): each command imports what it runs
    from lidarslam.experiments.bench2d import MatchBenchResult
    from lidarslam.experiments.pairs import ReferenceKind
    from lidarslam.experiments.trapezoid import TrapezoidResult
    from lidarslam.types.scan import LaserScan

_REFERENCES = ("auto", "ground_truth", "corrected", "relations", "odometry", "none")
LOG_HELP = "A 2D lidar log file, or a simulated one: sim:office, sim:corridor or sim:trapezoid[:sick|hokuyo|rplidar]."
REFERENCE_HELP = ("What pose errors are measured against: auto (exact poses for sim: logs, the SLAM-corrected poses "
                  "of *corrected* logs, else odometry, which is not a ground truth), ground_truth, corrected, {extra}"
                  "odometry or none.")  # fmt: skip
METHODS_HELP = "Matchers to run: features, icp, plicp, csm (repeat the option or separate with commas; default: all)."


def _dumps(obj: dict[str, Any]) -> str:
    from lidarslam.runs.folder import json_safe

    return json.dumps(json_safe(obj), allow_nan=False)


def load_log(log: str, *, count: int, seed: int) -> tuple[list[LaserScan], ReferenceKind]:
    """The scans of LOG and what their poses are worth (see the module docstring)."""
    from lidarslam.experiments.bench2d import simulated_log

    if log.startswith("sim:"):
        return simulated_log(log, count=count, seed=seed), "ground_truth"
    from lidarslam.cli.logs import read_log

    scans = read_log(Path(log))
    if not scans:
        raise EvalError(f"{log}: the log holds no scans")
    if "corrected" in Path(log).name and all(s.pose is not None for s in scans):
        return scans, "corrected"
    if all(s.odom is not None or s.pose is not None for s in scans):
        return scans, "odometry"
    return scans, "none"


def _reference(auto: ReferenceKind, option: str) -> ReferenceKind:
    if option not in _REFERENCES:
        raise EvalError(f"--reference must be one of {', '.join(_REFERENCES)}, got {option!r}")
    return auto if option == "auto" else option  # type: ignore[return-value]


def _methods(values: list[str] | None) -> tuple[str, ...]:
    from lidarslam.experiments.pairs import METHODS

    if not values:
        return METHODS
    out = tuple(m.strip() for v in values for m in v.split(",") if m.strip())
    unknown = [m for m in out if m not in METHODS]
    if unknown:
        raise EvalError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}")
    return out


def _fmt(value: float | None, scale: float = 1.0, digits: int = 3) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value * scale:.{digits}f}"


@app.command("match", short_help="Align two scans of a log and show the transform and its error.")
def match_command(
    log: Annotated[str, typer.Argument(metavar="LOG", help=LOG_HELP)],
    pair: Annotated[tuple[int, int], typer.Option(
        "--pair", metavar="I J", help="Indices of the reference scan and of the scan aligned to it.")] = (0, 1),
    method: Annotated[str, typer.Option(help="Matcher: features, icp, plicp or csm (correlative).")] = "features",
    noise_xy: Annotated[float, typer.Option(
        "--noise-xy", help="Random offset added to the initial guess, up to ± this many metres in x and y.")] = 0.0,
    noise_theta: Annotated[float, typer.Option(
        "--noise-theta", help="Random offset added to the initial guess's heading, up to ± degrees.")] = 0.0,
    seed: Annotated[int, typer.Option(help="Random seed of the offsets and of simulated logs.")] = 0,
    reference: Annotated[str, typer.Option(help=REFERENCE_HELP.format(extra=""))] = "auto",
    plot: Annotated[Path | None, typer.Option(help="Write a figure of the match (PNG).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as one JSON object.")] = False,
) -> None:
    """Align two scans of a log (--pair I J), starting from the log's relative pose between them plus any
    --noise offset; prints the transform, its covariance and the error against the reference."""
    import numpy as np

    from lidarslam.eval.pose import pose_error
    from lidarslam.experiments.pairs import perturbed, reference_relative
    from lidarslam.geometry import SE2
    from lidarslam.scan2d.matcher import match

    (method_name,) = _methods([method])
    i, j = pair
    scans, auto = load_log(log, count=max(i, j) + 1, seed=seed)
    kind = _reference(auto, reference)
    for k in (i, j):
        if not 0 <= k < len(scans):
            raise EvalError(f"{log}: scan index {k} out of range (the log has {len(scans)} scans)")
    try:
        T_ref = None if kind == "none" else reference_relative(scans, i, j, kind)
    except EvalError:
        T_ref = None
    rng = np.random.default_rng(seed)
    initial = perturbed(T_ref or SE2.identity(), rng, noise_xy, noise_theta)
    if method_name == "features":
        prepare_kernels(say_on_stderr)  # compiled (first run only) or loaded from the cache, outside the timing
    t0 = time.perf_counter()
    result = match(scans[i], scans[j], method=method_name, initial=initial)
    ms = (time.perf_counter() - t0) * 1000.0
    T = result.T_ref_cur
    out: dict[str, Any] = {
        "method": method_name, "pair": [i, j],
        "T_ref_cur": {"x": T.x, "y": T.y, "theta_deg": math.degrees(T.theta)},
        "initial": {"x": initial.x, "y": initial.y, "theta_deg": math.degrees(initial.theta)},
        "covariance": np.asarray(result.covariance).tolist(), "iterations": result.iterations,
        "converged": result.converged, "degenerate": result.degenerate, "score": result.score,
        "matches": int(result.matched_ref.shape[0]), "rmse_m": result.rmse_m, "ms": ms, "reference_kind": kind,
    }  # fmt: skip
    if T_ref is not None:
        err = pose_error(T, T_ref)
        out["reference"] = {"x": T_ref.x, "y": T_ref.y, "theta_deg": math.degrees(T_ref.theta)}
        out["trans_err_m"], out["rot_err_deg"] = err.trans_m, err.rot_deg
    if plot is not None:
        from lidarslam.scan2d.features import extract_features
        from lidarslam.viz.plots2d import plot_match

        shown = replace(result, details={**result.details, "initial": initial})
        plot_match(scans[i], scans[j], shown, plot, ref_features=extract_features(scans[i]),
                   cur_features=extract_features(scans[j]))  # fmt: skip
        out["plot"] = str(plot)
    if json_out:
        print(_dumps(out))
        return
    _print_match(out)


def _print_match(out: dict[str, Any]) -> None:
    c = console()
    t, cov = out["T_ref_cur"], out["covariance"]
    c.print(f"{out['method']} scan {out['pair'][1]} -> scan {out['pair'][0]}: "
            f"T_ref_cur = ({t['x']:.4f} m, {t['y']:.4f} m, {t['theta_deg']:.3f}°)")  # fmt: skip
    c.print("covariance (x m, y m, θ rad):")
    for row in cov:
        c.print("  " + "  ".join(f"{v: .3e}" for v in row))
    c.print(f"iterations {out['iterations']}, converged {out['converged']}, degenerate {out['degenerate']}, "
            f"{out['matches']} matches, rmse {_fmt(out['rmse_m'])} m, {out['ms']:.2f} ms")  # fmt: skip
    if "reference" in out:
        r = out["reference"]
        label = "odometry (not a ground truth)" if out["reference_kind"] == "odometry" else out["reference_kind"]
        c.print(f"reference, {label}: ({r['x']:.4f} m, {r['y']:.4f} m, {r['theta_deg']:.3f}°); "
                f"error {out['trans_err_m']:.4f} m, {out['rot_err_deg']:.3f}°")  # fmt: skip
    if "plot" in out:
        c.print(f"plot written to {out['plot']}")


@bench_app.command("match", short_help="Benchmark the matchers on scan pairs of a log.")
def bench_match_command(
    log: Annotated[str, typer.Argument(metavar="LOG", help=LOG_HELP)],
    pairs: Annotated[int, typer.Option(min=1, help="Number of consecutive scan pairs.")] = 50,
    methods: Annotated[list[str] | None, typer.Option(help=METHODS_HELP)] = None,
    noise_xy: Annotated[float, typer.Option(
        "--noise-xy", help="Random offset added to each initial guess, up to ± this many metres in x and y.")] = 0.1,
    noise_theta: Annotated[float, typer.Option(
        "--noise-theta", help="Random offset added to each initial guess's heading, up to ± degrees.")] = 5.0,
    seed: Annotated[int, typer.Option(help="Random seed of the offsets and of simulated logs.")] = 0,
    start: Annotated[int, typer.Option(min=0, help="Index of the first reference scan.")] = 0,
    stride: Annotated[int, typer.Option(
        min=1, help="Scans from each reference scan to the scan aligned to it.")] = 1,
    repeats: Annotated[int, typer.Option(
        min=1, help="Time each match this many times and keep the fastest.")] = 1,
    reference: Annotated[str, typer.Option(help=REFERENCE_HELP.format(
        extra="relations (the --relations file's), "))] = "auto",
    relations: Annotated[Path | None, typer.Option(help="A Freiburg relations file giving the pairs and their "
                       "reference poses (default: LOG's sibling <stem>.relations).")] = None,
    plot: Annotated[Path | None, typer.Option(help="Write box plots of errors and times (PNG).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object per method per line.")] = False,
) -> None:
    """Benchmark the matchers on scan pairs of a log, every method from the same perturbed initial guesses."""
    from lidarslam.eval.relations import read_relations
    from lidarslam.experiments.bench2d import MatchBenchConfig, relation_pairs, run_match_benchmark

    cfg = MatchBenchConfig(methods=_methods(methods), pairs=pairs, start=start, stride=stride,
                           noise_xy_m=noise_xy, noise_theta_deg=noise_theta, seed=seed, repeats=repeats)  # fmt: skip
    scans, auto = load_log(log, count=start + (pairs + 1) * stride, seed=seed)
    sibling = Path(log).with_name(Path(log).name.split(".")[0] + ".relations") if not log.startswith("sim:") else None
    if relations is None and reference in ("auto", "relations") and sibling is not None and sibling.exists():
        relations = sibling
    if reference == "relations" and relations is None:
        raise EvalError(f"{log}: --reference relations needs --relations FILE (no {sibling} found)")
    ref_pairs = relation_pairs(scans, read_relations(relations)) if relations is not None else None
    kind = "relations" if ref_pairs is not None else _reference(auto, reference)
    if "features" in cfg.methods:
        prepare_kernels(say_on_stderr)  # before the clock; the benchmark's untimed warm-up then loads them
    result = _run_with_progress(lambda progress: run_match_benchmark(
        scans, reference=kind, config=cfg, progress=progress, reference_pairs=ref_pairs), pairs,
        show=not json_out)  # fmt: skip
    if plot is not None:
        from lidarslam.viz.plots2d import plot_benchmark

        plot_benchmark(result, plot, title=f"{log}: {len(result.pair_indices)} pairs, reference {kind}")
    if json_out:
        for row in result.summaries:
            print(_dumps({**row.as_dict(), "log": log}))
        return
    print_bench_table(result, title=f"{log}: {len(result.pair_indices)} pairs, ±{noise_xy} m / ±{noise_theta}°")


def _run_with_progress(run: Any, total: int, *, show: bool) -> MatchBenchResult:
    if not show or total < 10:
        return run(None)
    from lidarslam.cli.progress import progress_bar

    start = time.perf_counter()
    with progress_bar("bench", "pairs") as bar:
        task = bar.add_task("matching", total=total, rate=0.0)
        return run(lambda done: bar.update(task, completed=done, rate=done / max(time.perf_counter() - start, 1e-9)))


def print_bench_table(result: MatchBenchResult, *, title: str) -> None:
    """The benchmark as a table, one row per method."""
    columns = ("method", "pairs", "t err med cm", "t err p90 cm", "θ err med °", "success", "feat err mean mm",
               "feat err max mm", "ms med", "ms p90", "failures")  # fmt: skip
    rows = [
        (r.method, str(r.pairs), _fmt(r.median_trans_err_m, 100, 2), _fmt(r.p90_trans_err_m, 100, 2),
         _fmt(r.median_rot_err_deg, 1, 3), _fmt(r.success_rate, 100, 1) + ("" if r.success_rate is None else " %"),
         _fmt(r.feature_err_mean_m, 1000, 1), _fmt(r.feature_err_max_m, 1000, 1), _fmt(r.median_ms, 1, 2),
         _fmt(r.p90_ms, 1, 2), str(r.failures))
        for r in result.summaries
    ]  # fmt: skip
    print_table(f"{title} (reference: {result.reference})", columns, rows)


@bench_app.command("trapezoid", short_help="The trapezoid-platform experiment of Ren, Liu & He (2021).")
def bench_trapezoid_command(
    seed: Annotated[int, typer.Option(
        help="Random seed of the viewpoints, the sensor noise and the initial guesses.")] = 0,
    methods: Annotated[list[str] | None, typer.Option(help=METHODS_HELP)] = None,
    refine: Annotated[bool, typer.Option("--refine", help="Also refine each method's nine pairwise alignments "
                      "with all ten scans, and print those results too.")] = False,
    refine_by: Annotated[str, typer.Option(help="How --refine refines: 'graph' (a pose graph over every "
                         "overlapping pair) or 'virtual' (each scan re-aligned to a virtual scan of the "
                         "others merged).")] = "graph",
    plot: Annotated[Path | None, typer.Option(help="Write the merged scans per method (PNG).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object per method per line.")] = False,
) -> None:
    """The trapezoid-platform experiment of Ren, Liu & He (2021), simulated.

    Ten RPLIDAR A2 scans of a trapezoidal platform from random viewpoints; each method aligns nine of them to
    the first; the platform's edge lengths are measured from the merged points and compared with the true
    ones. The 'ground_truth' row merges the scans at their exact poses: the error the sensor noise alone
    leaves. --refine adds rows refined with all ten scans (JSON "protocol": "pose_graph" or "virtual_scan";
    the paper's pairwise alignments are "pairwise")."""
    from lidarslam.experiments.multiview import MultiViewConfig
    from lidarslam.experiments.pairgraph import PoseGraphConfig
    from lidarslam.experiments.trapezoid import TrapezoidConfig, run_trapezoid

    refiners = {"graph": PoseGraphConfig, "virtual": MultiViewConfig}
    if refine_by not in refiners:
        raise EvalError(f"unknown --refine-by {refine_by!r}; valid: {', '.join(refiners)}")
    cfg = refiners[refine_by]() if refine else None
    if "features" in _methods(methods):
        prepare_kernels(say_on_stderr)
    result = run_trapezoid(seed, TrapezoidConfig(methods=_methods(methods), refine=cfg))
    if plot is not None:
        from lidarslam.viz.plots2d import plot_trapezoid

        plot_trapezoid(result, plot)
    if json_out:
        for row in (*result.rows, *result.refined):
            print(_dumps({**row.as_dict(), "seed": seed}))
        return
    print_trapezoid_table(result, seed=seed)


def print_trapezoid_table(result: TrapezoidResult, *, seed: int) -> None:
    """One table per protocol, one row per method: the edge-length errors of the merged scans."""
    blocks = [("pairwise: each of the nine scans aligned to the first, as in the paper", result.rows)]
    if result.refined:
        how = {"pose_graph": "a pose graph over every overlapping pair",
               "virtual_scan": "each scan re-aligned to a virtual scan of the other nine"}  # fmt: skip
        blocks.append((f"refined: the same, then {how.get(result.refined[0].protocol, '?')}", result.refined))
    columns = ("method", "mean rel err", "worst rel err", "worst edge (m)", "edges measured", "median ms", "total ms")
    for title, rows in blocks:
        cells = [
            (r.method, _fmt(r.mean_rel_err, 100, 2) + " %", _fmt(r.max_rel_err, 100, 2) + " %",
             "-" if r.worst_edge < 0 else f"{result.true_lengths_m[r.worst_edge]:.3f}", str(r.measured_edges),
             _fmt(r.median_ms, 1, 2), _fmt(r.total_ms, 1, 1))
            for r in rows
        ]  # fmt: skip
        print_table(f"trapezoid platform, seed {seed}, {title}: edge-length error of the merged scans", columns, cells)
    sys.stdout.flush()
