"""``lidarslam slam2d LOG --out DIR`` (the ``eval`` commands live in :mod:`lidarslam.cli.evaluate`).

A thin shell over :class:`lidarslam.slam2d.Slam2D`: read the log, feed the scans with a progress bar,
write the run folder (trajectory.tum, map.pgm/.yaml/.png, map.ply, graph.g2o, metrics.json, config.json, and
map2d.npz, the map that loads back: :mod:`lidarslam.slam2d.mapfile`).

``--continue DIR`` maps a new log of a place mapped before into the same map: the log is first localized in
``DIR``'s map2d.npz (no initial pose needed), then mapped on from there (:mod:`lidarslam.slam2d.continuation`);
the run folder holds the one map and pose graph of both, and this log's trajectory in the map's frame. The
config is the map's unless ``--config`` is given. A log never localized in the map is one line and exit 1.

Lidar only (the pose graph and the prediction without odometry, as the benchmark's condition (c)) with
``--no-odometry``, and by itself when no scan of the log has odometry; metrics.json says which
(``"odometry"``), config.json holds ``frontend.use_odometry``. What the reader reads past (a last line cut
mid-record) is one ``warning:`` line on stderr and in metrics.json's ``warnings``.

Ctrl-C lets the current scan finish, writes the scans done so far as a run marked ``"partial": true`` in
metrics.json, prints one line and exits 130; a second Ctrl-C stops at once and writes nothing. The folder
is written whole or not at all (:mod:`lidarslam.runs.folder`).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from lidarslam.cli.app import app
from lidarslam.cli.interrupt import INTERRUPTED, Interrupted, stop_on_ctrl_c
from lidarslam.cli.kernels import prepare_kernels
from lidarslam.cli.logs import read_log
from lidarslam.cli.mcap_out import EncodingOption, McapOption, check_encoding, write_slam2d_mcap
from lidarslam.cli.progress import progress_bar
from lidarslam.errors import SlamError

if TYPE_CHECKING:  # numpy, scipy and numba are imported by the command, not by --help
    from lidarslam.types import LaserScan

@app.command("slam2d", short_help="2D SLAM of a log: trajectory, occupancy map, pose graph.")
def slam2d_command(
    log: Annotated[Path, typer.Argument(
        metavar="LOG", help="A 2D lidar log (CARMEN .clf/.log/.gz, ROS bag, Hokuyo/YDLIDAR .dat).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (created).")],
    config: Annotated[Path | None, typer.Option("--config", help="JSON or TOML config overriding defaults.")] = None,
    plot: Annotated[bool, typer.Option("--plot", help="Also write map_trajectory.png with the graph.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the metrics as JSON.")] = False,
    no_odometry: Annotated[bool, typer.Option("--no-odometry",
        help="Lidar only: leave the log's odometry out (chosen by itself when the log has none).")] = False,
    mcap: Annotated[Path | None, McapOption] = None,
    mcap_encoding: Annotated[str, EncodingOption] = "foxglove",
    continue_from: Annotated[Path | None, typer.Option("--continue", metavar="DIR",
        help="A slam2d run folder of the same place: localize the log in its map, then extend it.")] = None,
) -> None:
    """2D SLAM of a log: trajectory, occupancy map, point map, pose graph and metrics."""
    from lidarslam.runs.folder import json_safe
    from lidarslam.runs.slam2d import write_slam2d_run
    from lidarslam.slam2d import Slam2D, Slam2DConfig
    from lidarslam.slam2d.continuation import Continuation
    from lidarslam.slam2d.mapfile import load_map2d

    check_encoding(mcap_encoding)

    saved = load_map2d(continue_from) if continue_from is not None else None
    if config is not None:
        cfg = Slam2DConfig.load(config)
    else:
        cfg = saved.slam2d_config() if saved is not None else Slam2DConfig()
    try:
        with progress_bar("slam2d", "scans", enabled=not as_json) as bar:
            scans, read_s, reader_warnings = _read_scans(log, bar)
            odometry = odometry_mode(scans, cfg.frontend.use_odometry, no_odometry=no_odometry)
            if odometry != "logged":
                cfg = dataclasses.replace(cfg, frontend=dataclasses.replace(cfg.frontend, use_odometry=False))
            # compiled on a first run (said, and outside time_slam_s), else loaded from numba's cache
            prepare_kernels(lambda message: bar.console.print(message, markup=False, highlight=False), slam2d=True,
                            matcher=cfg.frontend.feature_initial)
            task = bar.add_task(log.name, total=len(scans), rate=0.0)
            run: Slam2D | Continuation = Slam2D(cfg) if saved is None else Continuation(saved, cfg)
            start = time.perf_counter()

            def advance(done: int) -> None:
                if done % 10 == 0 or done == len(scans):
                    bar.update(task, completed=done, rate=done / max(time.perf_counter() - start, 1e-9))

            done, stopped = feed_scans(run, scans, advance)
            if not stopped:
                run.finish()
            run_s = time.perf_counter() - start
            bar.remove_task(task)
            slam = run.slam if isinstance(run, Continuation) else run
            if stopped and slam is None:
                raise Interrupted(f"{INTERRUPTED} before the log was localized in the map: nothing written")
            assert slam is not None
            if stopped and len(slam.keyframe_poses()) == slam.map_keyframes:
                raise Interrupted(f"{INTERRUPTED} before the first keyframe: nothing written")
            bar.add_task("writing the run folder", total=None, rate=0.0)
            metrics = write_slam2d_run(slam, out, read_s=read_s, run_s=run_s, plot=plot,
                                       scans_total=len(scans) if stopped else None, odometry=odometry,
                                       reader_warnings=reader_warnings)  # fmt: skip
            if mcap is not None:
                write_slam2d_mcap(mcap, slam, scans[:done], mcap_encoding)
    except KeyboardInterrupt:
        raise Interrupted(f"{INTERRUPTED}: nothing written") from None
    if stopped:
        raise Interrupted(f'{INTERRUPTED} after {done} of {len(scans)} scans: the partial run is in {out} '
                          '(metrics.json: "partial": true)')  # fmt: skip
    if as_json:
        typer.echo(json.dumps(json_safe(metrics), allow_nan=False))
        return
    typer.echo(
        f"{metrics['scans_used']} scans, {metrics['keyframes']} keyframes, "
        f"{metrics['closures_accepted']} closures accepted / {metrics['closures_rejected']} rejected, "
        f"{metrics['scans_per_s']:.1f} scans/s, {metrics['real_time_factor']:.1f}x real time -> {out}"
    )
    for warning in metrics["warnings"][len(reader_warnings):]:  # the reader's were said as they came
        typer.echo(f"warning: {warning}", err=True)


def _read_scans(log: Path, bar: Any) -> tuple[list[LaserScan], float, list[str]]:
    """Read the log under a progress task: (its scans, seconds, the reader's warnings, each also shown at once)."""
    reading = bar.add_task(f"reading {log.name}", total=None, rate=0.0)
    read_start = time.perf_counter()
    reader_warnings: list[str] = []

    def reader_warning(message: str) -> None:
        reader_warnings.append(message)
        bar.console.print(f"warning: {message}", markup=False, highlight=False, soft_wrap=True)

    scans = read_log(log, warn=reader_warning)
    if not scans:
        raise SlamError(f"{log}: the log holds no scans")
    bar.remove_task(reading)
    return scans, time.perf_counter() - read_start, reader_warnings


def odometry_mode(scans: Sequence[LaserScan], use_odometry: bool, *, no_odometry: bool) -> str:
    """What the run does with odometry, as metrics.json's ``"odometry"`` says it: "logged", or lidar only
    with the reason ("none (--no-odometry)", "none (the log has none)", "none (frontend.use_odometry =
    false)")."""
    if no_odometry:
        return "none (--no-odometry)"
    if all(scan.odom is None for scan in scans):
        return "none (the log has none)"
    return "logged" if use_odometry else "none (frontend.use_odometry = false)"


def feed_scans(slam: Any, scans: Sequence[LaserScan], advance: Callable[[int], None]) -> tuple[int, bool]:
    """Add the scans in order until the last or until Ctrl-C, which lets the scan being added finish so
    the map stays consistent; (scans added, whether Ctrl-C stopped it)."""
    with stop_on_ctrl_c() as stop:
        for k, scan in enumerate(scans):
            if stop.requested:
                return k, True
            slam.add_scan(scan)
            advance(k + 1)
        return len(scans), stop.requested
