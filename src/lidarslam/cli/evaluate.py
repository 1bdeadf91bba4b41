"""``lidarslam eval relations|ate|rpe|clouds``: metrics of a run against a reference, as thin shells.

Each command reads its files, calls one function of :mod:`lidarslam.eval` and prints one line (or ``--json``);
``--plot FILE`` draws the figure with :mod:`lidarslam.viz.eval_plots` (matplotlib is imported only then).
Unreadable files, empty trajectories and stamps that match nothing are :class:`LidarSlamError` s, which
:func:`lidarslam.cli.main.main` turns into one line on stderr and exit code 1.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from lidarslam.cli.app import eval_app

if TYPE_CHECKING:
    from lidarslam.geometry.trajectory import Trajectory


@eval_app.command("relations", short_help="Relation error of a trajectory (Kümmerle et al., 2009).")
def eval_relations_command(
    trajectory: Annotated[Path, typer.Argument(metavar="TRAJECTORY", help="Estimated trajectory (TUM).")],
    relations: Annotated[Path, typer.Argument(
        metavar="RELATIONS", help="Freiburg relations file: t1 t2 x y z roll pitch yaw per line.")],
    max_dt: Annotated[float, typer.Option("--max-dt", help="Stamp matching tolerance, seconds.")] = 0.01,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    plot: Annotated[Path | None, typer.Option(
        "--plot", help="Write a figure (PNG): errors over t1 and their histograms.")] = None,
) -> None:
    """Relation error of a trajectory: the error of its relative poses between the stamp pairs of a
    Freiburg relations file, as Kümmerle et al. (2009) define it."""
    from lidarslam.eval.relations import read_relations, relation_errors
    from lidarslam.io.tum import read_tum
    from lidarslam.runs.folder import json_safe

    rel = read_relations(relations)
    result = relation_errors(read_tum(trajectory), rel, max_dt_s=max_dt)
    if plot is not None:
        from lidarslam.viz.eval_plots import plot_relations

        plot_relations(plot, rel, result)
    if as_json:
        typer.echo(json.dumps(json_safe(result.summary()), allow_nan=False))
        return
    typer.echo(
        f"translation {result.trans_mean_m:.4f} ± {result.trans_std_m:.4f} m, "
        f"rotation {result.rot_mean_deg:.3f} ± {result.rot_std_deg:.3f} deg, "
        f"squared {result.trans_sq_mean_m2:.5f} ± {result.trans_sq_std_m2:.5f} m², "
        f"{result.rot_sq_mean_deg2:.3f} ± {result.rot_sq_std_deg2:.3f} deg²; "
        f"{result.used} relations used, {result.missing} missing"
    )


PLANAR_Z_SPAN_M = 1e-3  # a trajectory whose heights span less than this, and
PLANAR_TILT_DEG = 0.5  # whose z axis tilts less than this from the world's, moves in the plane


def out_of_plane(traj: Trajectory) -> str | None:
    """Why ``traj`` is not planar ("z spans 0.41 m", "tilts up to 12.3°"), or None when it is."""
    import numpy as np

    z = traj.poses[:, 2, 3]
    if np.ptp(z) > PLANAR_Z_SPAN_M:
        return f"z spans {np.ptp(z):.3g} m"
    tilt_deg = np.degrees(np.arccos(np.clip(traj.poses[:, 2, 2], -1.0, 1.0)))
    if tilt_deg.max() > PLANAR_TILT_DEG:
        return f"tilts up to {tilt_deg.max():.3g}°"
    return None


def choose_alignment(est: Trajectory, ref: Trajectory) -> tuple[str, str]:
    """(alignment, why): SE(3) when either trajectory moves in 3D, SE(2) when both stay in the plane."""
    for name, traj in (("reference", ref), ("estimate", est)):
        reason = out_of_plane(traj)
        if reason is not None:
            return "se3", f"the {name} moves in 3D ({reason})"
    return "se2", "both trajectories are planar"


@eval_app.command("ate", short_help="Absolute trajectory error after se3 or se2 alignment.")
def eval_ate_command(
    trajectory: Annotated[Path, typer.Argument(metavar="TRAJECTORY", help="Estimated trajectory (TUM).")],
    reference: Annotated[Path, typer.Argument(metavar="REFERENCE", help="Reference trajectory (TUM).")],
    alignment: Annotated[str | None, typer.Option(
        "--align", "--alignment", help="se2 (planar), se3, sim3 or none. Default: se3 when either trajectory "
        "moves in 3D (its height varies or it tilts), se2 when both are planar.")] = None,
    max_dt: Annotated[float, typer.Option("--max-dt", help="Stamp matching tolerance, seconds.")] = 0.02,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    plot: Annotated[Path | None, typer.Option(
        "--plot", help="Write a figure (PNG): top view coloured by error, error over time.")] = None,
) -> None:
    """Absolute trajectory error after aligning the estimate onto the reference (SE(3) for 3D motion, SE(2)
    for planar; the alignment used is printed)."""
    from lidarslam.errors import EvalError
    from lidarslam.eval.trajectory import ate
    from lidarslam.io.tum import read_tum
    from lidarslam.runs.folder import json_safe

    if alignment is not None and alignment not in ("se2", "se3", "sim3", "none"):
        raise EvalError(f"--align must be se2, se3, sim3 or none, got {alignment!r}")
    est, ref = read_tum(trajectory), read_tum(reference)
    if alignment is None:
        alignment, reason = choose_alignment(est, ref)
    else:
        reason = f"--align {alignment}"
    result = ate(est, ref, alignment=alignment, max_dt_s=max_dt)  # type: ignore[arg-type]
    if plot is not None:
        from lidarslam.viz.eval_plots import plot_ate

        plot_ate(plot, est, ref, result, max_dt_s=max_dt)
    summary = {
        "rmse_m": result.rmse_m,
        "mean_m": result.mean_m,
        "median_m": result.median_m,
        "max_m": result.max_m,
        "pairs": result.pairs,
        "alignment": result.alignment,
        "alignment_reason": reason,
    }
    if as_json:
        typer.echo(json.dumps(json_safe(summary), allow_nan=False))
        return
    typer.echo(
        f"ATE ({result.alignment} alignment: {reason}) rmse {result.rmse_m:.4f} m, mean {result.mean_m:.4f} m, "
        f"median {result.median_m:.4f} m, max {result.max_m:.4f} m over {result.pairs} poses"
    )


@eval_app.command("rpe", short_help="Relative pose error, as evo_rpe computes it.")
def eval_rpe_command(
    trajectory: Annotated[Path, typer.Argument(metavar="TRAJECTORY", help="Estimated trajectory (TUM).")],
    reference: Annotated[Path, typer.Argument(metavar="REFERENCE", help="Reference trajectory (TUM).")],
    delta: Annotated[float, typer.Option("--delta", help="Pose pair distance, in --unit.")] = 1,
    unit: Annotated[str, typer.Option(
        "--unit", help="frames, s (elapsed time) or m (path travelled by the estimate).")] = "frames",
    all_pairs: Annotated[bool, typer.Option(
        "--all-pairs", help="Every pose starts a pair (evo's --all_pairs), not only consecutive ones.")] = False,
    max_dt: Annotated[float, typer.Option("--max-dt", help="Stamp matching tolerance, seconds.")] = 0.02,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    plot: Annotated[Path | None, typer.Option(
        "--plot", help="Write a figure (PNG): errors over time and their histograms.")] = None,
) -> None:
    """Relative pose error, as evo_rpe computes it: translation (m) and rotation (deg) of pose pairs --delta
    apart."""
    from lidarslam.errors import EvalError
    from lidarslam.eval.trajectory import rpe
    from lidarslam.io.tum import read_tum
    from lidarslam.runs.folder import json_safe

    if unit not in ("frames", "s", "m"):
        raise EvalError(f"--unit must be frames, s or m, got {unit!r}")
    est, ref = read_tum(trajectory), read_tum(reference)
    result = rpe(est, ref, delta=delta, unit=unit, all_pairs=all_pairs, max_dt_s=max_dt)  # type: ignore[arg-type]
    if plot is not None:
        from lidarslam.viz.eval_plots import plot_rpe

        plot_rpe(plot, est, result)
    if as_json:
        typer.echo(json.dumps(json_safe(result.summary()), allow_nan=False))
        return
    frames = int(result.delta)
    step = f"{frames} frame{'s' * (frames != 1)}" if result.unit == "frames" else f"{result.delta:g} {result.unit}"
    typer.echo(
        f"RPE over {step} ({'all' if all_pairs else 'consecutive'} pairs, {result.pairs}): "
        f"translation rmse {result.trans_rmse_m:.4f} m, mean {result.trans_mean_m:.4f}, "
        f"median {result.trans_median_m:.4f}, max {result.trans_max_m:.4f}; "
        f"rotation rmse {result.rot_rmse_deg:.3f} deg, mean {result.rot_mean_deg:.3f}, "
        f"median {result.rot_median_deg:.3f}, max {result.rot_max_deg:.3f}"
    )


@eval_app.command("clouds", short_help="Distances between two aligned point clouds, and each map's crispness.")
def eval_clouds_command(
    source: Annotated[Path, typer.Argument(metavar="SOURCE", help="Aligned cloud (PLY/PCD), compared against TARGET.")],
    target: Annotated[Path | None, typer.Argument(
        metavar="TARGET", help="Reference cloud (PLY/PCD) in the same frame, e.g. map3d's map_reference.ply "
        "(the same frames at the reference's poses). Without it only SOURCE's crispness is printed.")] = None,
    overlap_m: Annotated[float, typer.Option(
        "--overlap", help="Points of SOURCE within this distance of TARGET, metres, count as overlapping.")] = 0.05,
    radius_m: Annotated[float, typer.Option(
        "--radius", help="Crispness: neighbourhood radius of the local plane fits, metres.")] = 0.1,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Distances between two aligned point clouds: MSE (cm²), mean (cm), Hausdorff (m), and the same over the
    overlap (the cloud metrics of Kazan, "Indoor SLAM using ICP and an iPhone"); and the crispness of each, which
    needs no reference: the spread of the points about planes fitted in small neighbourhoods, cm (a doubled or
    smeared wall raises it)."""
    from lidarslam.errors import EvalError
    from lidarslam.eval.clouds import cloud_metrics
    from lidarslam.eval.crispness import map_crispness
    from lidarslam.io.pointcloud import read_points
    from lidarslam.runs.folder import json_safe

    src = read_points(source).points
    if target is None:  # the crispness is all there is to say: a cloud without surfaces is an error
        crisp = map_crispness(src, radius_m=radius_m)
        if as_json:
            typer.echo(json.dumps(json_safe({"crispness": crisp.as_dict()}), allow_nan=False))
        else:
            typer.echo(f"crispness of {source.name}: {crisp.summary()}")
        return
    dst = read_points(target).points
    m = cloud_metrics(src, dst, overlap_radius_m=overlap_m)
    result: dict[str, object] = dict(m.as_dict())
    lines = [f"MSE {m.mse_cm2:.2f} cm², mean {m.mean_cm:.2f} cm, Hausdorff {m.hausdorff_m:.3f} m; "
             f"overlap {100 * m.overlap_fraction:.1f}%: MSE {m.overlap_mse_cm2:.2f} cm², "
             f"mean {m.overlap_mean_cm:.2f} cm, RMSE {m.overlap_rmse_cm:.2f} cm"]
    for key, path, pts in (("crispness", source, src), ("crispness_target", target, dst)):
        try:  # beside the distances, a cloud without surfaces only goes unmeasured
            crisp = map_crispness(pts, radius_m=radius_m)
        except EvalError as err:
            result[key] = None
            lines.append(f"crispness of {path.name}: not measured ({err})")
            continue
        result[key] = crisp.as_dict()
        lines.append(f"crispness of {path.name}: {crisp.summary()}")
    if as_json:
        typer.echo(json.dumps(json_safe(result), allow_nan=False))
        return
    typer.echo("\n".join(lines))
