"""Figures of trajectory evaluation, in the manner of evo's: ATE on a top view, relation errors over time.

matplotlib's object API (``Figure``, Agg canvas), no pyplot state; written to PNG (or any suffix matplotlib
knows). Never imported by the core: ``lidarslam eval ... --plot`` calls these after computing the metric.
Relation and RPE figures share one layout: per error kind, the errors over time and their histogram.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import EvalError, WriterError
from lidarslam.eval.relations import Relations, RelationsResult
from lidarslam.eval.trajectory import AteResult, RpeResult, associate
from lidarslam.geometry.trajectory import Trajectory

AXIS_NAMES = ("x", "y", "z")
REF_COLOUR = "0.45"
ERROR_CMAP = "plasma"


def _figure(width_in: float, height_in: float) -> Any:
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), layout="constrained")


def _save(fig: Any, path: str | Path) -> None:
    try:
        fig.savefig(str(path), dpi=120)
    except (OSError, ValueError) as err:
        raise WriterError(f"{path}: cannot write the plot: {err}") from err


def top_view_axes(points: NDArray[np.float64], *, planar: bool) -> tuple[int, int]:
    """The two axes (indices into x, y, z) to draw: x-y when planar, else the two of largest spread.

    points: (N, 3) metres; the pair is returned in x, y, z order.
    """
    if planar:
        return 0, 1
    spread = np.ptp(points, axis=0)
    first, second = sorted(int(k) for k in np.argsort(-spread, kind="stable")[:2])
    return first, second


def ate_aligned_positions(
    est: Trajectory, ref: Trajectory, result: AteResult, *, max_dt_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Stamps (N,) s, the aligned estimate (N, 3) and the reference (N, 3) of the poses ``result`` paired.

    The estimate is moved by ``result.T_ref_est`` into the reference's frame (z kept for se2, as ``ate`` does);
    the association is redone with the same tolerance and must give the errors of ``result`` again.
    """
    assoc = associate(est, ref, max_dt_s=max_dt_s)
    est_xyz = est.positions[assoc.est_index]
    ref_xyz = ref.positions[assoc.ref_index]
    T = result.T_ref_est
    aligned = est_xyz @ T[:3, :3].T + T[:3, 3]
    if result.alignment == "se2":
        aligned[:, 2] = est_xyz[:, 2]
    diff = aligned - ref_xyz
    errors = np.linalg.norm(diff[:, :2] if result.alignment == "se2" else diff, axis=1)
    if errors.shape != result.errors_m.shape or not np.allclose(errors, result.errors_m, atol=1e-9):
        raise EvalError(f"the ATE result's {result.pairs} errors are not those of the {errors.size} poses that "
                        f"associate within {max_dt_s} s: pass the trajectories and max_dt_s of the ATE")
    return est.stamps[assoc.est_index], aligned, ref_xyz


def plot_ate(path: str | Path, est: Trajectory, ref: Trajectory, result: AteResult, *, max_dt_s: float) -> None:
    """Top view of the reference (grey) and the aligned estimate coloured by its position error, and the
    error over time beneath, with RMSE / mean / max in the title."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize

    stamps, aligned, _ = ate_aligned_positions(est, ref, result, max_dt_s=max_dt_s)
    errors = result.errors_m
    planar = result.alignment == "se2" or (est.is_planar and ref.is_planar)
    a, b = top_view_axes(np.vstack((ref.positions, aligned)), planar=planar)
    fig = _figure(9.0, 10.0)
    top, bottom = fig.subplots(2, 1, height_ratios=(3.2, 1.0))
    whole_ref = ref.positions
    top.plot(whole_ref[:, a], whole_ref[:, b], "--", color=REF_COLOUR, lw=1.0, label="reference")
    norm = Normalize(vmin=0.0, vmax=max(float(errors.max()), 1e-12))
    xy = aligned[:, [a, b]]
    if len(xy) > 1:
        segments = np.stack((xy[:-1], xy[1:]), axis=1)
        lines = LineCollection(list(segments), cmap=ERROR_CMAP, norm=norm, linewidths=2.0)
        lines.set_array(0.5 * (errors[:-1] + errors[1:]))
        top.add_collection(lines)
    points = top.scatter(xy[:, 0], xy[:, 1], c=errors, cmap=ERROR_CMAP, norm=norm, s=6, zorder=3)
    top.plot(xy[0, 0], xy[0, 1], "o", mfc="none", mec="k", ms=9, label="start")
    top.plot([], [], "-", lw=2.0, color=points.cmap(0.6), label="estimate, aligned (colour: error)")
    fig.colorbar(points, ax=top, label="position error [m]", shrink=0.8)
    top.set_xlabel(f"{AXIS_NAMES[a]} [m]")
    top.set_ylabel(f"{AXIS_NAMES[b]} [m]")
    top.set_aspect("equal", adjustable="datalim")
    top.autoscale_view()
    top.legend(loc="best", fontsize=8)
    top.set_title(
        f"ATE ({result.alignment} alignment): RMSE {result.rmse_m:.4f} m, mean {result.mean_m:.4f} m, "
        f"max {result.max_m:.4f} m over {result.pairs} poses"
    )
    t = stamps - stamps[0]
    bottom.plot(t, errors, "-", color="tab:purple", lw=1.0, label="error")
    bottom.axhline(result.rmse_m, color="k", ls="--", lw=0.8, label=f"RMSE {result.rmse_m:.4f} m")
    bottom.axhline(result.mean_m, color="tab:green", ls=":", lw=1.0, label=f"mean {result.mean_m:.4f} m")
    bottom.set_xlabel(f"time since {stamps[0]:.3f} s [s]")
    bottom.set_ylabel("position error [m]")
    bottom.set_ylim(bottom=0.0)
    bottom.grid(alpha=0.3)
    bottom.legend(loc="upper left", fontsize=8)
    _save(fig, path)


def plot_relations(path: str | Path, relations: Relations, result: RelationsResult) -> None:
    """Translational (m) and rotational (deg) relation errors over time (t1) and their histograms,
    mean ± std in the titles."""
    t1 = relations.t1[result.used_index]
    if t1.size != result.trans_errors_m.size:
        raise EvalError(f"{t1.size} used relations but {result.trans_errors_m.size} errors: mismatched result")
    rows = (
        ErrorRow("translational error", "m", result.trans_errors_m, f"{result.trans_mean_m:.4f} ± "
                 f"{result.trans_std_m:.4f} m", result.trans_mean_m, result.trans_std_m, "tab:blue"),
        ErrorRow("rotational error", "deg", result.rot_errors_deg, f"{result.rot_mean_deg:.3f} ± "
                 f"{result.rot_std_deg:.3f} deg", result.rot_mean_deg, result.rot_std_deg, "tab:red"),
    )
    title = f"Relation errors (Kümmerle et al. 2009): {result.used} relations used, {result.missing} missing"
    _error_figure(path, t1, "t1", rows, title, count_label="relations")


def plot_rpe(path: str | Path, est: Trajectory, result: RpeResult) -> None:
    """Translational (m) and rotational (deg) RPE of each pair over the stamp of its second pose (as evo
    draws it) and their histograms; RMSE / mean / median / max in the titles."""
    stamps = est.stamps[result.est_pair_index[:, 1]]
    rows = (
        ErrorRow("translational RPE", "m", result.trans_errors_m,
                 f"RMSE {result.trans_rmse_m:.4f}, mean {result.trans_mean_m:.4f}, median "
                 f"{result.trans_median_m:.4f}, max {result.trans_max_m:.4f} m",
                 result.trans_mean_m, result.trans_std_m, "tab:blue"),
        ErrorRow("rotational RPE", "deg", result.rot_errors_deg,
                 f"RMSE {result.rot_rmse_deg:.3f}, mean {result.rot_mean_deg:.3f}, median "
                 f"{result.rot_median_deg:.3f}, max {result.rot_max_deg:.3f} deg",
                 result.rot_mean_deg, result.rot_std_deg, "tab:red"),
    )
    frames = int(result.delta)
    delta = f"{frames} frame{'s' * (frames != 1)}" if result.unit == "frames" else f"{result.delta:g} {result.unit}"
    pairing = "all pairs" if result.all_pairs else "consecutive pairs"
    _error_figure(path, stamps, "stamp", rows, f"RPE for delta {delta}, {pairing}: {result.pairs} pairs",
                  count_label="pose pairs")


@dataclass(frozen=True)
class ErrorRow:
    """One row of an error figure: (K,) errors in ``unit``, a statistics text, mean ± std for the band."""

    name: str
    unit: str
    errors: NDArray[np.float64]
    stats: str
    mean: float
    std: float
    colour: str

    @property
    def digits(self) -> int:
        """Decimals of the histogram's mean ± std: 0.1 mm and 0.001 deg."""
        return 4 if self.unit == "m" else 3


def _error_figure(path: str | Path, stamps: NDArray[np.float64], stamp_name: str, rows: tuple[ErrorRow, ...],
                  title: str, *, count_label: str) -> None:
    """Each row: the errors over ``stamps`` (K,) s with the mean and a ± std band, and their histogram."""
    fig = _figure(12.0, 3.5 * len(rows))
    axes = fig.subplots(len(rows), 2, width_ratios=(2.4, 1.0), squeeze=False)
    t0 = float(stamps.min())
    order = np.argsort(stamps, kind="stable")
    for row, (over_time, hist) in zip(rows, axes, strict=True):
        over_time.plot(stamps[order] - t0, row.errors[order], ".", color=row.colour, ms=3, alpha=0.7)
        over_time.axhline(row.mean, color="k", ls="--", lw=0.8, label="mean")
        over_time.axhspan(max(row.mean - row.std, 0.0), row.mean + row.std, color=row.colour, alpha=0.12,
                          label="± std")
        over_time.set_title(f"{row.name}: {row.stats}")
        over_time.set_xlabel(f"{stamp_name} since {t0:.3f} s [s]")
        over_time.set_ylabel(f"{row.name} [{row.unit}]")
        over_time.set_ylim(bottom=0.0)
        over_time.grid(alpha=0.3)
        over_time.legend(loc="upper right", fontsize=8)
        hist.hist(row.errors, bins=min(50, max(5, row.errors.size // 10)), color=row.colour, alpha=0.8)
        hist.axvline(row.mean, color="k", ls="--", lw=0.8)
        hist.set_title(f"histogram: {row.mean:.{row.digits}f} ± {row.std:.{row.digits}f} {row.unit}")
        hist.set_xlabel(f"{row.name} [{row.unit}]")
        hist.set_ylabel(count_label)
    fig.suptitle(title)
    _save(fig, path)
