"""Figures of trajectory evaluation, in the manner of evo's: ATE on a top view, relation errors over time.

matplotlib's object API (``Figure``, Agg canvas), no pyplot state; written to PNG (or any suffix matplotlib
knows). Never imported by the core: ``lidarslam eval ... --plot`` calls these after computing the metric.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import EvalError, WriterError
from lidarslam.eval.relations import Relations, RelationsResult
from lidarslam.eval.trajectory import AteResult, associate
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
    t = t1 - t1.min()
    fig = _figure(12.0, 7.0)
    axes = fig.subplots(2, 2, width_ratios=(2.4, 1.0))
    rows = (
        ("translational error", "m", result.trans_errors_m, result.trans_mean_m, result.trans_std_m, "tab:blue", 4),
        ("rotational error", "deg", result.rot_errors_deg, result.rot_mean_deg, result.rot_std_deg, "tab:red", 3),
    )
    for (name, unit, err, mean, std, colour, digits), (over_time, hist) in zip(rows, axes, strict=True):
        order = np.argsort(t, kind="stable")
        over_time.plot(t[order], err[order], ".", color=colour, ms=3, alpha=0.7)
        over_time.axhline(mean, color="k", ls="--", lw=0.8, label=f"mean {mean:.{digits}f} {unit}")
        over_time.axhspan(max(mean - std, 0.0), mean + std, color=colour, alpha=0.12, label="± std")
        over_time.set_title(f"{name}: {mean:.{digits}f} ± {std:.{digits}f} {unit}")
        over_time.set_xlabel(f"t1 since {t1.min():.3f} s [s]")
        over_time.set_ylabel(f"{name} [{unit}]")
        over_time.set_ylim(bottom=0.0)
        over_time.grid(alpha=0.3)
        over_time.legend(loc="upper right", fontsize=8)
        hist.hist(err, bins=min(50, max(5, err.size // 10)), color=colour, alpha=0.8)
        hist.axvline(mean, color="k", ls="--", lw=0.8)
        hist.set_title(f"histogram: {mean:.{digits}f} ± {std:.{digits}f} {unit}")
        hist.set_xlabel(f"{name} [{unit}]")
        hist.set_ylabel("relations")
    fig.suptitle(f"Relation errors (Kümmerle et al. 2009): {result.used} relations used, {result.missing} missing")
    _save(fig, path)
