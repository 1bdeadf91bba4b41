"""2D SLAM benchmark (issue 12): every 2D log of ../shared/data/lidar2d, three odometry conditions, peers beside.

    .venv/bin/python benchmarks/bench_slam2d.py [--only NAME]... [--conditions a,b,c] [--seed N] [--no-peers]
                                                [--json PATH] [--pictures DIR] [--write-docs]

One row per log × condition × method. Conditions: (a) odometry as logged; (b) the logged odometry degraded
by ``lidarslam.sim.odometry.degrade_odometry`` (+3 % scale, 1.5°/m heading drift, 2 cm / 0.5° white noise
per step, ``--seed``); (c) no odometry (``odom`` None on every scan). A log without odometry gets (c) only.
Methods: ``lidarslam.slam2d.Slam2D`` with its default config (the same for every log and condition);
yag-slam (OpenKarto) under every condition; KISS-ICP (2D odometry, it never reads odometry) once per log,
shown under (c); the odometry input itself under (a) where it is not the reference and under (b).

Metrics: ATE rmse / max after SE(2) alignment against the radish logs' SLAM-corrected poses (``scan.pose``,
paired by scan index: their stamps are 0 or coarse); mit-csail: the Kümmerle relations, and (as on every log
without reference poses) ATE against our own condition-(a) trajectory; closures accepted / rejected; wall and
CPU seconds of the pipeline alone (reading excluded) and the real-time factor (the log's duration over wall
time, where its stamps increase); and for every map the reference-free ``lidarslam.eval.map_consistency``
figures, on a grid of every ``stride``-th scan drawn at the method's poses (the same scans for every method
of a log). ``--write-docs`` replaces the "## 2D SLAM" section of docs/BENCHMARKS.md (its hand-written ``###``
subsections are kept), draws one gallery PNG per log into docs/img/slam2d/ and saves
benchmarks/results/slam2d.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = (ROOT / ".." / "shared" / "data" / "lidar2d").resolve()
IMG = ROOT / "docs" / "img" / "slam2d"
sys.path.insert(0, str(Path(__file__).resolve().parent))

from docsections import replace_section  # noqa: E402
from lidarslam.errors import SlamError  # noqa: E402
from lidarslam.eval.map_consistency import map_consistency  # noqa: E402
from lidarslam.eval.relations import read_relations, relation_errors  # noqa: E402
from lidarslam.eval.trajectory import ate  # noqa: E402
from lidarslam.geometry import SE2  # noqa: E402
from lidarslam.geometry.align import umeyama  # noqa: E402
from lidarslam.geometry.trajectory import Trajectory  # noqa: E402
from lidarslam.io.registry import read_scans  # noqa: E402
from lidarslam.sim.odometry import degrade_odometry  # noqa: E402
from lidarslam.slam2d import Slam2D  # noqa: E402
from lidarslam.slam2d.config import GridConfig  # noqa: E402
from lidarslam.slam2d.deskew import beam_points, beam_times, deskew  # noqa: E402
from lidarslam.slam2d.grid import OccupancyGrid, build_occupancy_grid  # noqa: E402
from lidarslam.types import LaserScan  # noqa: E402
from report_slam2d import CONDITIONS, KISS, ODOM, OURS, REF, YAG, Row, markdown, plot_gallery  # noqa: E402

LOGS: dict[str, str] = {
    "mit-csail": "mit-csail/mit-csail.clf",
    "radish aces": "radish-corrected/aces-corrected.log.gz",
    "radish csail": "radish-corrected/csail-corrected.log.gz",
    "radish edmonton": "radish-corrected/edmonton-corrected.log.gz",
    "radish fhw": "radish-corrected/fhw-corrected.log.gz",
    "radish freiburg-079": "radish-corrected/freiburg-079-corrected.log.gz",
    "radish freiburg-101": "radish-corrected/freiburg-101-corrected.log.gz",
    "radish intel": "radish-corrected/intel-corrected.log.gz",
    "radish orebro": "radish-corrected/orebro-corrected.log.gz",
    "sick-laserazos": "sick-laserazos/laserazosSM3.log",
    "hokuyo-urg-mines": "hokuyo-urg-mines/exp1.dat",
    "ydlidar-x4 193828": "ydlidar-x4/run-193828.dat",
    "ydlidar-x4 194250": "ydlidar-x4/run-194250.dat",
    "hokuyo-rosbag1": "hokuyo-rosbag1/demo.bag",
}
GRID_BEAMS = 150_000  # beams per map-consistency grid: every stride-th scan, stride from the log's size


def _stamps_ok(scans: list[LaserScan]) -> bool:
    s = np.array([x.stamp for x in scans])
    return bool(s.size > 1 and np.all(np.diff(s) > 0))


def _duration(scans: list[LaserScan]) -> float:
    return scans[-1].stamp - scans[0].stamp if _stamps_ok(scans) else float("nan")


def _traj(scans: list[LaserScan], poses: list[SE2]) -> Trajectory:
    stamps = [s.stamp for s in scans] if _stamps_ok(scans) else list(range(len(scans)))
    return Trajectory.from_se2(np.array(stamps, dtype=float), poses)


def _reference(name: str, scans: list[LaserScan]) -> list[SE2] | None:
    if name.startswith("radish") and all(s.pose is not None for s in scans):
        return [s.pose for s in scans if s.pose is not None]
    return None


def condition_input(scans: list[LaserScan], condition: str, seed: int) -> list[LaserScan]:
    if condition == "b":
        return degrade_odometry(scans, seed=seed)
    if condition == "c":
        return [replace(s, odom=None) for s in scans]
    return scans


def run_ours(name: str, condition: str, scans: list[LaserScan]) -> tuple[Row, Slam2D]:
    from lidarslam.slam2d._kernels import warm_up

    warm_up()  # numba's compile (first run on a machine) is not the pipeline's time
    slam = Slam2D()
    wall, cpu = time.perf_counter(), time.process_time()
    for scan in scans:
        slam.add_scan(scan)
    slam.finish()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    m = slam.metrics_dict()
    poses = slam.poses()
    # Leading scans with too few returns to anchor the map get no pose: they stand at the first one here, so
    # every row pairs with the log scan by scan (ydlidar-x4 194250's first scan has 2 returns).
    poses = [poses[0]] * (len(scans) - len(poses)) + poses if poses else poses
    row = Row(name, condition, OURS, len(scans), wall, cpu, _duration(scans), m["keyframes"],
              m["closures_accepted"], m["closures_rejected"], extra={"metrics": m}, poses=poses)  # fmt: skip
    return row, slam


def run_peer(name: str, condition: str, scans: list[LaserScan], runner: Callable[..., Any], label: str) -> Row:
    cpu = time.process_time()
    try:
        peer = runner(scans)
    except Exception as err:  # a peer that cannot run is reported, not fatal
        return Row(name, condition, label, len(scans), note=f"failed: {type(err).__name__}: {err}"[:200])
    cpu = time.process_time() - cpu
    return Row(name, condition, peer.name, len(scans), peer.seconds, cpu, _duration(scans),
               closures_accepted=peer.closures, note=peer.note, poses=peer.poses)  # fmt: skip


def odometry_row(name: str, condition: str, scans: list[LaserScan]) -> Row:
    poses = [s.odom for s in scans if s.odom is not None]
    return Row(name, condition, ODOM, len(scans), note="the odometry the methods were given", poses=poses)


def run_log(name: str, scans: list[LaserScan], conditions: list[str], seed: int, peers: bool) -> list[Row]:
    """Every method on one log under each condition, timed; metrics come after (:func:`evaluate`)."""
    from peers_slam2d import run_kiss_icp, run_yag_slam

    has_odom = all(s.odom is not None for s in scans)
    reference = _reference(name, scans)
    rows: list[Row] = []
    for c in conditions:
        if c in "ab" and not has_odom:
            rows.append(Row(name, c, "–", len(scans), note="no odometry in log"))
            continue
        given = condition_input(scans, c, seed)
        try:
            row, slam = run_ours(name, c, given)
        except Exception as err:  # the pipeline is under development: a crash is a row, and the run goes on
            traceback.print_exc()
            rows.append(Row(name, c, OURS, len(scans), note=f"failed: {type(err).__name__}: {err}"[:200]))
            slam = None
        else:
            rows.append(row)
            _progress(row)
        if slam is not None and name == "mit-csail" and c == "a":
            from mitcsail_slam2d import closure_check, relations_audit

            row.extra["closure_check"] = closure_check(slam)
            row.extra["relations_audit"] = relations_audit(scans, slam)
        if c == "b" or (c == "a" and reference is None):  # radish odometry (a) is the reference itself
            rows.append(odometry_row(name, c, given))
        if peers:
            rows.append(run_peer(name, c, given, run_yag_slam, YAG))
            _progress(rows[-1])
            if c == "c":  # KISS-ICP never reads odometry: one run per log, shown as a row of (c)
                rows.append(run_peer(name, c, given, run_kiss_icp, KISS))
                _progress(rows[-1])
    if reference is not None:
        rows.append(Row(name, "ref", REF, len(scans), note="the radish corrected poses (scan.pose)", poses=reference))
    return rows


def _progress(r: Row) -> None:
    print(f"  {r.log} ({r.condition}) {r.method}: {r.wall_s:.1f} s wall {r.cpu_s:.1f} s CPU {r.note}",
          file=sys.stderr, flush=True)  # fmt: skip


def _ate(scans: list[LaserScan], est: list[SE2], ref: list[SE2]) -> dict[str, float]:
    a = ate(_traj(scans, est), _traj(scans, ref), alignment="se2")
    return {"rmse_m": a.rmse_m, "max_m": a.max_m}


def _aligned(poses: list[SE2], onto: list[SE2]) -> list[SE2]:
    """``poses`` moved by the rigid SE(2) transform that best lays their positions onto ``onto``'s."""
    R, t, _ = umeyama(np.array([[p.x, p.y] for p in poses]), np.array([[p.x, p.y] for p in onto]))
    T = SE2(float(t[0]), float(t[1]), math.atan2(R[1, 0], R[0, 0]))
    return [T @ p for p in poses]


def rasterise(scans: list[LaserScan], poses: list[SE2], stride: int, *, deskewed: bool = False
              ) -> tuple[OccupancyGrid, np.ndarray]:
    """The occupancy grid of every ``stride``-th scan at ``poses`` (T_world_base) and its beam end points.

    ``deskewed``: the poses are for the end of each timed sweep (ours: ``LaserScan.time_increment``), so such a
    scan's returns are drawn moved there by the motion of the same trajectory, as our map draws them; the peers
    take each scan as one instant and get it as it is."""
    idx = range(0, len(scans), stride)
    origins = [poses[k].apply(scans[k].T_base_laser.translation[None, :])[0] for k in idx]
    clouds = [poses[k].apply(_points(scans, poses, k, deskewed)) for k in idx]
    return build_occupancy_grid(origins, clouds, GridConfig()), np.vstack(clouds)


def _points(scans: list[LaserScan], poses: list[SE2], k: int, deskewed: bool) -> np.ndarray:
    """Scan ``k``'s returns in the base frame, de-skewed by the step from pose k - 1 to k when asked and timed."""
    scan = scans[k]
    if not deskewed or scan.time_increment == 0.0 or k == 0 or scan.stamp <= scans[k - 1].stamp:
        return scan.points_in_base()
    points, _ = beam_points(scan, 0.0, math.inf)
    twist = poses[k - 1].between(poses[k]).as_vector() / (scan.stamp - scans[k - 1].stamp)
    return deskew(points, beam_times(scan, 0.0, math.inf), twist)


def evaluate(name: str, scans: list[LaserScan], rows: list[Row]) -> dict[str, tuple[OccupancyGrid, np.ndarray, Row]]:
    """Fill every row's metrics; returns the gallery's grids and end points, all in one frame, and their rows:
    "ref" (the reference poses or yag-slam's map), "a", "b", "c" (ours)."""
    reference = _reference(name, scans)
    ours_a = next((r.poses for r in rows if r.method == OURS and r.condition == "a" and r.poses), None)
    rel = read_relations(DATA / "mit-csail" / "mit-csail.relations") if name == "mit-csail" else None
    # The gallery's frame: the reference poses, else yag-slam's map (a), else its (c), else ours.
    yag = [r.poses for c in "ac" for r in rows if r.method == YAG and r.condition == c and r.poses]
    frame = reference or (yag[0] if yag else None) or ours_a or next((r.poses for r in rows if r.poses), None)
    stride = max(1, math.ceil(sum(s.beam_count for s in scans) / GRID_BEAMS))
    grids: dict[str, tuple[OccupancyGrid, np.ndarray, Row]] = {}
    for r in rows:
        if r.poses is None:
            continue
        if reference is not None and r.method != REF:
            r.ate_ref = _ate(scans, r.poses, reference)
        if reference is None and ours_a is not None and not (r.method == OURS and r.condition == "a"):
            r.ate_ours_a = _ate(scans, r.poses, ours_a)
        if rel is not None:
            r.relations = relation_errors(_traj(scans, r.poses), rel).summary()
        t = time.process_time()
        try:
            poses = _aligned(r.poses, frame) if frame is not None else r.poses
            grid, ends = rasterise(scans, poses, stride, deskewed=r.method == OURS)
        except SlamError as exc:  # a trajectory that ran away spans more cells than a grid may hold
            r.extra["map_error"] = str(exc)
            continue
        r.map = map_consistency(grid, ends).summary() | {"stride": stride}
        r.extra["map_cpu_s"] = time.process_time() - t
        if r.method == REF or (r.method == YAG and r.poses is frame):
            grids.setdefault("ref", (grid, ends, r))
        if r.method == OURS:
            grids[r.condition] = (grid, ends, r)
    return grids


def time_command(path: Path, runs: int) -> dict[str, Any]:
    """``lidarslam slam2d LOG --out DIR`` as a user runs it, ``runs`` times in fresh processes (start-up, reading,
    SLAM, grid and every output): each run's wall seconds and their median. The package's bytecode is compiled
    first, as ``pip install`` leaves it (an editable checkout, with PYTHONDONTWRITEBYTECODE set, would otherwise
    compile every module again in each run)."""
    import lidarslam

    exe = Path(sys.executable).with_name("lidarslam")
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(Path(lidarslam.__file__).parent)], check=True)
    walls = []
    for _ in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            subprocess.run([str(exe), "slam2d", str(path), "--out", f"{tmp}/run"], check=True, capture_output=True)
            walls.append(time.perf_counter() - start)
    return {"log": path.name, "runs_s": walls, "median_s": statistics.median(walls)}


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--only", action="append", help="log name(s) from LOGS (repeatable)")
    parser.add_argument("--conditions", default="a,b,c", help="comma-separated subset of a,b,c (default all)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the degraded odometry of condition (b)")
    parser.add_argument("--no-peers", action="store_true", help="lidarslam only (no yag-slam, no KISS-ICP)")
    parser.add_argument("--command-runs", type=int, default=3,
                        help="times the whole lidarslam slam2d command is run on mit-csail first (0: not)")
    parser.add_argument("--json", type=Path, help="also write every row as JSON here")
    parser.add_argument("--pictures", type=Path, help="draw the map gallery PNGs into this folder")
    parser.add_argument("--write-docs", action="store_true",
                        help="replace the '## 2D SLAM' section of BENCHMARKS.md, draw the gallery into "
                             "docs/img/slam2d/, save benchmarks/results/slam2d.json")  # fmt: skip
    args = parser.parse_args()
    conditions = [c.strip() for c in args.conditions.split(",") if c.strip()]
    if not conditions or set(conditions) - set(CONDITIONS):
        print(f"--conditions takes a comma-separated subset of a,b,c, got {args.conditions!r}", file=sys.stderr)
        return 1
    unknown = set(args.only or []) - set(LOGS)
    if unknown:
        print(f"--only: unknown log(s) {sorted(unknown)}; known: {', '.join(LOGS)}", file=sys.stderr)
        return 1
    if not DATA.exists():
        print(f"real data not available: {DATA} is absent", file=sys.stderr)
        return 1
    pictures = IMG if args.write_docs else args.pictures
    rows: list[Row] = []
    galleries: dict[str, str] = {}
    started = time.perf_counter()
    command_timing = None
    if args.command_runs > 0 and (DATA / LOGS["mit-csail"]).exists() and (not args.only or "mit-csail" in args.only):
        command_timing = time_command(DATA / LOGS["mit-csail"], args.command_runs)  # first: the machine is quietest
        print(f"lidarslam slam2d mit-csail: {command_timing['median_s']:.2f} s median", file=sys.stderr, flush=True)
    for name, rel in LOGS.items():
        if args.only and name not in args.only:
            continue
        path = DATA / rel
        if not path.exists():
            print(f"skip {name}: {path} is absent", file=sys.stderr)
            continue
        try:
            scans = read_scans(path)
        except Exception as err:
            print(f"skip {name}: {err}", file=sys.stderr)
            rows.append(Row(name, "–", OURS, 0, note=f"unreadable: {err}"))
            continue
        print(f"{name}: {len(scans)} scans", file=sys.stderr, flush=True)
        log_rows = run_log(name, scans, conditions, args.seed, not args.no_peers)
        grids = evaluate(name, scans, log_rows)
        if pictures is not None and grids:
            galleries[name] = plot_gallery(pictures, name, grids)
        rows += log_rows
    command = "python benchmarks/bench_slam2d.py" + "".join(f' --only "{n}"' for n in args.only or [])
    command += f" --conditions {args.conditions}" if conditions != list(CONDITIONS) else ""
    command += f" --seed {args.seed}"
    command += (" --no-peers" if args.no_peers else "") + " --write-docs"
    section = markdown(rows, command=command, seed=args.seed, galleries=galleries, command_timing=command_timing,
                       image_prefix="img/slam2d/" if args.write_docs else f"{pictures}/")  # fmt: skip
    print(section)
    print(f"total {time.perf_counter() - started:.0f} s wall", file=sys.stderr)
    payload = {"command": command, "seed": args.seed, "conditions": conditions,
               "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
               "command_timing": command_timing, "rows": [r.as_json() for r in rows]}  # fmt: skip
    if args.write_docs:
        replace_section(ROOT / "docs" / "BENCHMARKS.md", "## 2D SLAM", section)
        (ROOT / "benchmarks" / "results" / "slam2d.json").write_text(json.dumps(payload, indent=1, default=str))
    if args.json:
        args.json.write_text(json.dumps(payload, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
