"""Figures of 2D scan matching in the manner of the seed's: both scans, their features, the matches;
benchmark box plots; the merged trapezoid scans. matplotlib with the Agg backend, written to files.

Never imported by the core: the CLI and the benchmarks call these after computing their results.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lidarslam.errors import WriterError
from lidarslam.experiments.bench2d import MatchBenchResult
from lidarslam.experiments.pairs import POSE_REFERENCES, laser_pose
from lidarslam.experiments.trapezoid import TrapezoidResult
from lidarslam.geometry import SE2
from lidarslam.scan2d.features import FeatureSet
from lidarslam.scan2d.result import MatchResult
from lidarslam.types.scan import LaserScan

REF_COLOUR = "#1f77b4"
CUR_COLOUR = "#d62728"


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, out: Path | str) -> Path:
    path = Path(out)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=130, bbox_inches="tight")
    except OSError as err:
        raise WriterError(f"cannot write the plot {path}: {err}") from err
    finally:
        _pyplot().close(fig)
    return path


def _draw_features(ax: Any, fs: FeatureSet, colour: str, label: str, style: str = "-") -> None:
    for k in range(fs.line_count):
        e = fs.line_endpoints[k]
        ax.plot(e[:, 0], e[:, 1], style, color=colour, lw=2.2, alpha=0.85, label=None if k else f"{label} segments")
    if fs.corner_count:
        ax.plot(fs.corner_points[:, 0], fs.corner_points[:, 1], "s", mfc="none", mec=colour, ms=7, mew=1.5,
                label=f"{label} corners")  # fmt: skip


def plot_match(
    ref: LaserScan,
    cur: LaserScan,
    result: MatchResult,
    out: Path | str,
    *,
    ref_features: FeatureSet | None = None,
    cur_features: FeatureSet | None = None,
    title: str | None = None,
) -> Path:
    """Two panels: left the raw scans at the initial guess (when ``result.details['initial']`` is an SE2) or
    unaligned, right the reference and the current scan aligned by ``result.T_ref_cur`` with the extracted
    segments and corners of both and a thin line between each matched pair. Returns the written path."""
    plt = _pyplot()
    T = result.T_ref_cur
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.2))
    initial = result.details.get("initial")
    T0 = initial if isinstance(initial, SE2) else SE2.identity()
    p_ref, p_cur = ref.points(), cur.points()
    for ax, Tc, name in ((axes[0], T0, "before" if isinstance(initial, SE2) else "unaligned"), (axes[1], T, "aligned")):
        ax.plot(p_ref[:, 0], p_ref[:, 1], ".", color=REF_COLOUR, ms=2.0, label="reference scan")
        q = Tc.apply(p_cur)
        ax.plot(q[:, 0], q[:, 1], ".", color=CUR_COLOUR, ms=2.0, label="current scan")
        ax.plot([0.0], [0.0], "^", color=REF_COLOUR, ms=8)
        ax.plot([Tc.x], [Tc.y], "^", color=CUR_COLOUR, ms=8)
        ax.set_title(name)
    ax = axes[1]
    if ref_features is not None:
        _draw_features(ax, ref_features, "#0b3d91", "reference")
    if cur_features is not None:
        _draw_features(ax, cur_features.transformed(T), "#ff7f0e", "current", "--")
    if result.matched_ref.shape[0]:
        # the correspondences the method used, drawn where they were before and after the alignment
        mr = result.matched_ref
        for a, Tc in ((axes[0], T0), (axes[1], T)):
            for s in np.stack((mr, Tc.apply(result.matched_cur)), axis=1):
                a.plot(s[:, 0], s[:, 1], "-", color="#2ca02c", lw=0.9)
            a.plot(mr[:, 0], mr[:, 1], ".", color="#2ca02c", ms=4)
        ax.plot([], [], "-", color="#2ca02c", lw=0.9, label=f"{mr.shape[0]} matched points")
    for a in axes:
        a.set_aspect("equal", adjustable="datalim")
        a.grid(True, lw=0.3)
        a.set_xlabel("x (m, reference laser frame)")
        a.set_ylabel("y (m)")
    axes[1].legend(loc="upper right", fontsize=7, framealpha=0.8)
    head = title or f"{result.method}: T_ref_cur = ({T.x:.3f} m, {T.y:.3f} m, {math.degrees(T.theta):.2f}°)"
    fig.suptitle(f"{head}; {result.iterations} iterations, converged={result.converged}")
    return _save(fig, out)


def plot_benchmark(result: MatchBenchResult, out: Path | str, *, title: str | None = None) -> Path:
    """Box plots per method: translation and rotation error (when a reference exists), the seed's feature
    error and the time per match (log scale)."""
    plt = _pyplot()
    methods = [s.method for s in result.summaries]
    by = {m: [r for r in result.records if r.method == m] for m in methods}
    panels: list[tuple[str, list[list[float]], bool]] = []
    if result.reference in POSE_REFERENCES:
        panels.append(("translation error (m)", [[r.trans_err_m or 0.0 for r in by[m]] for m in methods], False))
        panels.append(("rotation error (deg)", [[r.rot_err_deg or 0.0 for r in by[m]] for m in methods], False))
    fe = [[r.feature_err_mean_m for r in by[m] if math.isfinite(r.feature_err_mean_m)] for m in methods]
    panels.append(("mean feature error (m)", fe, False))
    panels.append(("time per match (ms)", [[r.ms for r in by[m]] for m in methods], True))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.4), squeeze=False)
    for ax, (label, data, log) in zip(axes[0], panels, strict=True):
        ax.boxplot([d if d else [float("nan")] for d in data], showfliers=True)
        ax.set_xticks(range(1, len(methods) + 1), methods, rotation=30, ha="right")
        ax.set_title(label)
        if log:
            ax.set_yscale("log")
        ax.grid(True, axis="y", lw=0.3)
    fig.suptitle(title or f"{len(result.pair_indices)} pairs, reference: {result.reference}")
    fig.tight_layout()
    return _save(fig, out)


def plot_trapezoid(result: TrapezoidResult, out: Path | str, *, methods: Sequence[str] | None = None) -> Path:
    """One panel per method: the ten scans merged by that method's estimates in the world frame, the
    platform's true outline, and the mean / worst edge-length error in the title."""
    plt = _pyplot()
    names = list(methods) if methods is not None else [r.method for r in result.rows]
    rows = {r.method: r for r in result.rows}
    cols = min(3, len(names))
    nrows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 4.2 * nrows), squeeze=False)
    T_world_0 = laser_pose(result.scans[0], "ground_truth", 0)
    for ax, name in zip(axes.reshape(-1), names, strict=False):
        row = rows[name]
        colours = plt.cm.tab10(np.linspace(0, 1, len(result.scans)))
        for s, T, c in zip(result.scans, result.estimates[name], colours, strict=True):
            q = (T_world_0 @ T).apply(s.points())
            ax.plot(q[:, 0], q[:, 1], ".", ms=1.0, color=c)
        verts = row.edges.vertices
        outline = np.vstack((verts, verts[:1]))
        ax.plot(outline[:, 0], outline[:, 1], "k-", lw=0.8)
        ax.set_title(f"{name}: mean {100 * row.mean_rel_err:.2f} %, worst {100 * row.max_rel_err:.2f} %")
        lo, hi = np.nanmin(verts, axis=0) - 0.6, np.nanmax(verts, axis=0) + 0.6  # the platform, not the hall
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, lw=0.3)
    for ax in axes.reshape(-1)[len(names):]:
        ax.axis("off")
    fig.suptitle("trapezoid platform: ten RPLIDAR A2 scans merged (black: measured outline)")
    fig.tight_layout()
    return _save(fig, out)
