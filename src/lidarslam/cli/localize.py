"""``lidarslam localize LOG --map DIR --out OUT``: localization in a saved 2D map, the map left unchanged.

A thin shell over :class:`lidarslam.slam2d.localize.Localizer`: load ``DIR/map2d.npz`` (written by
``lidarslam slam2d``), read the log, localize every scan, write ``trajectory.tum`` (the localized scans) and
``localization.json`` (per scan: status, pose, score, covariance, why not localized; and a summary). No
initial pose is needed; ``--initial X Y THETA`` (metres, radians, in the map frame) is used when given.
Ctrl-C writes the scans done so far, marked ``"partial": true``, and exits 130.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from lidarslam.cli.app import app
from lidarslam.cli.interrupt import INTERRUPTED, Interrupted, stop_on_ctrl_c
from lidarslam.cli.localization_report import report_localization
from lidarslam.cli.logs import read_log
from lidarslam.cli.progress import progress_bar
from lidarslam.errors import SlamError

RUN_FILES = ("trajectory.tum", "localization.json")


@app.command("localize", short_help="Localize a 2D log in a saved map, from anywhere.")
def localize_command(
    log: Annotated[Path, typer.Argument(metavar="LOG", help="A 2D lidar log (as for slam2d).")],
    map_dir: Annotated[Path, typer.Option("--map", help="A slam2d run folder (its map2d.npz).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (created).")],
    initial: Annotated[
        tuple[float, float, float] | None,
        typer.Option(
            "--initial",
            metavar="X Y THETA",
            help="Start pose in the map frame (m, m, rad); else a global search.",
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Localize every scan of LOG in the map of a slam2d run folder; the map is not changed."""
    from lidarslam.geometry import SE2
    from lidarslam.slam2d.deskew import SweepMotion
    from lidarslam.slam2d.localize import Localizer
    from lidarslam.slam2d.mapfile import load_map2d

    saved = load_map2d(map_dir)
    frontend = saved.config.get("frontend", {})
    min_range, max_range = float(frontend.get("min_range_m", 0.05)), float(frontend.get("max_range_m", 40.0))
    # a spinning scanner's sweep moved to its end by the motion localized so far, as the map's run took it
    motion = SweepMotion(enabled=bool(frontend.get("deskew_sweep", True)))
    try:
        with progress_bar("localize", "scans", enabled=not as_json) as bar:
            scans = read_log(log, warn=lambda m: bar.console.print(f"warning: {m}", markup=False, highlight=False))
            if not scans:
                raise SlamError(f"{log}: the log holds no scans")
            localizer = Localizer.in_map(saved)
            task = bar.add_task(log.name, total=len(scans), rate=0.0)
            rows: list[dict[str, Any]] = []
            start = time.perf_counter()
            with stop_on_ctrl_c() as stop:
                for k, scan in enumerate(scans):
                    if stop.requested:
                        break
                    given = SE2(*initial) if (initial is not None and k == 0) else None
                    t = time.perf_counter()
                    stamp, points = motion.points(scan, min_range, max_range)
                    res = localizer.localize(points, scan.odom, given)
                    motion.update(res.fixed, stamp)
                    rows.append(_row(k, stamp, res, time.perf_counter() - t))
                    if (k + 1) % 10 == 0 or k + 1 == len(scans):
                        bar.update(task, completed=k + 1, rate=(k + 1) / max(time.perf_counter() - start, 1e-9))
            summary = _summary(rows, len(scans), time.perf_counter() - start, map_dir)
            _write(out, rows, summary)
    except KeyboardInterrupt:
        raise Interrupted(f"{INTERRUPTED}: nothing written") from None
    report_localization(summary, unit="scan", done=len(rows), total=len(scans), out=out, as_json=as_json)


def _row(index: int, stamp: float, res: Any, seconds: float) -> dict[str, Any]:
    pose = None if res.pose is None else [res.pose.x, res.pose.y, res.pose.theta]
    cov = None if res.covariance is None else res.covariance.tolist()
    return {"scan": index, "stamp": stamp, "status": res.status, "pose": pose, "score": res.score,
            "covariance": cov, "reason": res.reason, "seconds": seconds}  # fmt: skip


def _summary(rows: list[dict[str, Any]], total: int, seconds: float, map_dir: Path) -> dict[str, Any]:
    localized = [r for r in rows if r["pose"] is not None and r["status"] != "lost"]
    return {
        "map": str(map_dir), "scans": total, "scans_done": len(rows), "partial": len(rows) < total,
        "localized": len(localized), "first_localized_scan": localized[0]["scan"] if localized else None,
        "statuses": {s: sum(r["status"] == s for r in rows) for s in ("global", "tracked", "lost", "not localized")},
        "time_s": seconds, "scans_per_s": len(rows) / max(seconds, 1e-9),
    }  # fmt: skip


def _write(out: Path, rows: list[dict[str, Any]], summary: dict[str, Any]) -> None:
    import numpy as np

    from lidarslam.geometry import SE2
    from lidarslam.geometry.trajectory import Trajectory
    from lidarslam.io.tum import write_tum
    from lidarslam.runs.folder import json_safe, staged_run_folder

    with staged_run_folder(out, outputs=RUN_FILES) as stage:
        done = [r for r in rows if r["pose"] is not None]
        stamps = np.array([r["stamp"] for r in done], dtype=np.float64)
        poses = [r["pose"] for r in done]
        write_tum(stage / "trajectory.tum", Trajectory.from_se2(stamps, [SE2(*p) for p in poses]))
        body = {"summary": summary, "scans": rows}
        (stage / "localization.json").write_text(json.dumps(json_safe(body), indent=1, allow_nan=False) + "\n")
