"""2D SLAM benchmark: every real 2D log of ../shared/data/lidar2d through lidarslam.slam2d, peers beside it.

    .venv/bin/python benchmarks/bench_slam2d.py [--no-peers] [--only NAME] [--write-docs]

- mit-csail: the Kümmerle et al. (2009) relation metric against mit-csail.relations, beside the published
  Cartographer figure (Hess et al. 2016) and the raw odometry; peers yag-slam (OpenKarto) and KISS-ICP
  (2D odometry) run in the same process on the same scans.
- radish-corrected: ATE (SE(2) alignment) against the logs' SLAM-corrected FLASER poses (their stamps are
  0 or coarse, so the poses are paired by scan index).
- every other log: time, keyframes, closures (no ground truth).

Wall time is the pipeline alone (reading excluded); the real-time factor is the log's own duration over
it. CPU seconds are given too, since the machine is shared and wall time moves with its load.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = (ROOT / ".." / "shared" / "data" / "lidar2d").resolve()
sys.path.insert(0, str(Path(__file__).resolve().parent))

from docsections import replace_section  # noqa: E402
from lidarslam.eval.relations import read_relations, relation_errors  # noqa: E402
from lidarslam.eval.trajectory import ate  # noqa: E402
from lidarslam.geometry import SE2  # noqa: E402
from lidarslam.geometry.trajectory import Trajectory  # noqa: E402
from lidarslam.io.registry import read_scans  # noqa: E402
from lidarslam.scan2d import LaserScan  # noqa: E402
from lidarslam.slam2d import Slam2D  # noqa: E402

CARTOGRAPHER = {"trans": (0.0319, 0.0363), "rot": (0.369, 0.365)}
LOGS: dict[str, str] = {
    "mit-csail": "mit-csail/mit-csail.clf",
    "radish csail": "radish-corrected/csail-corrected.log.gz",
    "radish freiburg-101": "radish-corrected/freiburg-101-corrected.log.gz",
    "radish orebro": "radish-corrected/orebro-corrected.log.gz",
    "radish edmonton": "radish-corrected/edmonton-corrected.log.gz",
    "sick-laserazos": "sick-laserazos/laserazosSM3.log",
    "hokuyo-urg-mines": "hokuyo-urg-mines/exp1.dat",
    "ydlidar-x4 193828": "ydlidar-x4/run-193828.dat",
    "ydlidar-x4 194250": "ydlidar-x4/run-194250.dat",
    "hokuyo-rosbag1": "hokuyo-rosbag1/demo.bag",
}


@dataclass
class Row:
    log: str
    method: str
    scans: int
    wall_s: float
    cpu_s: float = float("nan")
    duration_s: float = float("nan")
    keyframes: int | None = None
    closures: str = ""
    accuracy: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def rtf(self) -> float:
        return self.duration_s / self.wall_s if self.wall_s > 0 else float("nan")

    @property
    def rtf_cpu(self) -> float:
        return self.duration_s / self.cpu_s if self.cpu_s > 0 else float("nan")


def _stamps_ok(scans: list[LaserScan]) -> bool:
    s = np.array([x.stamp for x in scans])
    return bool(s.size > 1 and np.all(np.diff(s) > 0))


def _traj(scans: list[LaserScan], poses: list[SE2]) -> Trajectory:
    stamps = [s.stamp for s in scans] if _stamps_ok(scans) else list(range(len(scans)))
    return Trajectory.from_se2(np.array(stamps, dtype=float), poses)


def _accuracy(name: str, scans: list[LaserScan], poses: list[SE2]) -> tuple[str, dict[str, Any]]:
    if name == "mit-csail":
        r = relation_errors(_traj(scans, poses), read_relations(DATA / "mit-csail" / "mit-csail.relations"))
        text = f"{r.trans_mean_m:.4f} ± {r.trans_std_m:.4f} m, {r.rot_mean_deg:.3f} ± {r.rot_std_deg:.3f}°"
        return text, {"relations": r.summary()}
    if name.startswith("radish") and all(s.pose is not None for s in scans):
        ref = _traj(scans, [s.pose for s in scans if s.pose is not None])
        a = ate(_traj(scans, poses), ref, alignment="se2")
        return f"ATE {a.rmse_m:.3f} m rmse (max {a.max_m:.2f} m)", {"ate_rmse_m": a.rmse_m, "ate_max_m": a.max_m}
    return "", {}


def closure_check(slam: Slam2D, window: int = 10) -> dict[str, Any]:
    """Every accepted closure of a mit-csail run against the relations around it.

    For closure scans (a, b): the relations with one end within ``window`` scans of a and the other within
    ``window`` of b (they span the closure), else those with an end near a or b; their largest errors
    (a wrong closure shows as decimetres), and the closure's chi² against the refined graph.
    """
    r = relation_errors(slam.trajectory(), read_relations(DATA / "mit-csail" / "mit-csail.relations"))
    stamps = np.array(slam.scan_stamps)
    rel = read_relations(DATA / "mit-csail" / "mit-csail.relations")
    i1 = np.searchsorted(stamps, rel.t1 - 1e-3)
    i2 = np.searchsorted(stamps, rel.t2 - 1e-3)
    out = []
    for c in slam.metrics_dict()["closure_checks"]:
        a, b = c["scans"]
        near_a1, near_a2 = np.abs(i1 - a) <= window, np.abs(i2 - a) <= window
        near_b1, near_b2 = np.abs(i1 - b) <= window, np.abs(i2 - b) <= window
        span = (near_a1 & near_b2) | (near_b1 & near_a2)
        kind = "spanning"
        if not span.any():
            span, kind = near_a1 | near_a2 | near_b1 | near_b2, "local"
        out.append({
            "scans": [int(a), int(b)],
            "chi2_final": round(float(c["chi2_final"]), 2),
            "relations": int(span.sum()),
            "kind": kind,
            "max_trans_m": round(float(r.trans_errors_m[span].max()), 4) if span.any() else None,
            "max_rot_deg": round(float(r.rot_errors_deg[span].max()), 3) if span.any() else None,
        })
    return {"closures": out, "worst_trans_m": max((o["max_trans_m"] or 0.0) for o in out) if out else None}


def relations_audit(scans: list[LaserScan], slam: Slam2D, short_span: int = 5) -> dict[str, Any]:
    """What the mit-csail relations are made of, and our errors split by the relations' span.

    - ``short`` / ``long``: our mean errors on relations at most ``short_span`` scans apart, and on the others;
    - ``on_lattice``: short relations whose translation differs from the log's odometry by a vector of a
      5 cm grid (its length within 1.5 mm of 5 cm · sqrt(i² + j²)), ``odometry_equal`` those where it is
      zero (1 mm), ``heading_lattice`` those whose heading differs by 0.25° steps (plus one common offset):
      the reference was searched around the odometry on that lattice, so it carries its resolution;
    - ``lattice_floor``: our own relative poses against the nearest point of that lattice around the
      odometry: what a reference of that resolution scores against the trajectory it was made from;
    - ``heading_steps_off``: short relations whose heading lies in the same 0.25° step as ours, one step
      off, two or more;
    - ``triangles``: the mean closure error of the relations that form triangles (three independent
      measurements of one loop).
    """
    rel = read_relations(DATA / "mit-csail" / "mit-csail.relations")
    r = relation_errors(slam.trajectory(), rel)
    stamps = np.array(slam.scan_stamps)
    i1 = np.searchsorted(stamps, rel.t1 - 1e-3)
    i2 = np.searchsorted(stamps, rel.t2 - 1e-3)
    short = np.abs(i2 - i1) <= short_span
    poses = slam.poses()
    step, turn = 0.05, math.radians(0.25)
    grid = np.array(sorted({step * math.hypot(i, j) for i in range(-8, 9) for j in range(-8, 9)}))
    same, on_grid, heading, lattice, steps = [], [], [], [], []
    for k, T in enumerate(rel.poses):
        a, b = int(i1[k]), int(i2[k])
        oa, ob = scans[a].odom, scans[b].odom
        if oa is None or ob is None:
            continue
        odo, est = oa.between(ob), poses[a].between(poses[b])
        shift = math.hypot(T.x - odo.x, T.y - odo.y)
        if not short[k]:
            continue
        same.append(shift < 1e-3)
        on_grid.append(float(np.abs(grid - shift).min()) < 1.5e-3)
        heading.append((T.theta - odo.theta) / turn % 1.0)
        steps.append(((T.theta - odo.theta) / turn, (est.theta - odo.theta) / turn))
        q = SE2(odo.x + step * round((est.x - odo.x) / step), odo.y + step * round((est.y - odo.y) / step),
                odo.theta + turn * round((est.theta - odo.theta) / turn))  # fmt: skip
        e = q.inverse() @ est
        lattice.append((math.hypot(e.x, e.y), abs(math.degrees(e.theta))))  # short relations only
    pairs = {(int(a), int(b)): T for a, b, T in zip(i1, i2, rel.poses, strict=True)}
    starting: dict[int, list[int]] = {}
    for a, b in pairs:
        starting.setdefault(a, []).append(b)
    tri = []
    for (a, b), T_ab in pairs.items():
        for d in starting.get(b, []):
            if (a, d) in pairs:
                e = pairs[(a, d)].inverse() @ (T_ab @ pairs[(b, d)])
                tri.append((math.hypot(e.x, e.y), abs(math.degrees(e.theta))))
    lat = np.array(lattice).reshape(-1, 2)
    # Which 0.25° step of the reference's lattice our heading falls in, against the reference's own step.
    st_a = np.array(steps).reshape(-1, 2)
    offset = float(np.median(st_a[:, 0] % 1.0))
    off_by = np.abs(np.round(st_a[:, 0] - offset) - np.round(st_a[:, 1] - offset))
    steps_off = [int(np.sum(off_by == 0)), int(np.sum(off_by == 1)), int(np.sum(off_by >= 2))]
    tri_a = np.array(tri).reshape(-1, 2)
    te, re = r.trans_errors_m, r.rot_errors_deg
    return {
        "short": {"span": short_span, "n": int(short.sum()), "trans_m": float(te[short].mean()),
                  "rot_deg": float(re[short].mean())},
        "long": {"n": int((~short).sum()), "trans_m": float(te[~short].mean()), "rot_deg": float(re[~short].mean())},
        "odometry_equal": int(np.sum(same)), "on_lattice": int(np.sum(on_grid)),
        "heading_lattice": _common_offset(np.array(heading)), "heading_steps_off": steps_off,
        "relations": len(rel),
        "lattice_floor": {"trans_m": float(lat[:, 0].mean()), "rot_deg": float(lat[:, 1].mean())},
        "triangles": {"n": len(tri), "trans_m": float(tri_a[:, 0].mean()) if tri else None,
                      "rot_deg": float(tri_a[:, 1].mean()) if tri else None},
    }  # fmt: skip


def _common_offset(fractions: np.ndarray) -> int:
    """How many fractional parts (of 0.25° steps) lie within 0.02 of their median: one common offset."""
    if fractions.size == 0:
        return 0
    d = np.abs(fractions - np.median(fractions))
    return int(np.count_nonzero(np.minimum(d, 1.0 - d) < 0.02))


def run_ours(name: str, scans: list[LaserScan]) -> tuple[Row, Slam2D]:
    from lidarslam.slam2d._kernels import warm_up

    warm_up()  # numba's compile (first run on a machine) is not the pipeline's time
    slam = Slam2D()
    wall, cpu = time.perf_counter(), time.process_time()
    for scan in scans:
        slam.add_scan(scan)
    slam.finish()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    m = slam.metrics_dict()
    acc, extra = _accuracy(name, scans, slam.poses())
    extra["metrics"] = m
    if name == "mit-csail":
        extra["closure_check"] = closure_check(slam)
        extra["relations_audit"] = relations_audit(scans, slam)
    row = Row(name, "lidarslam slam2d", len(scans), wall, cpu, m["data_duration_s"], m["keyframes"],
              f"{m['closures_accepted']} / {m['closures_rejected']}", acc, extra)  # fmt: skip
    return row, slam


def run_peers(name: str, scans: list[LaserScan]) -> list[Row]:
    from peers_slam2d import run_kiss_icp, run_yag_slam

    rows = []
    duration = scans[-1].stamp - scans[0].stamp if _stamps_ok(scans) else float("nan")
    for runner in (run_yag_slam, run_kiss_icp):
        cpu = time.process_time()
        try:
            peer = runner(scans)
        except Exception as err:  # a peer that cannot run is reported, not fatal
            rows.append(Row(name, runner.__name__, len(scans), float("nan"), accuracy=f"failed: {err}"))
            continue
        cpu = time.process_time() - cpu
        acc, extra = _accuracy(name, scans, peer.poses)
        rows.append(Row(name, peer.name, len(scans), peer.seconds, cpu, duration, None, "", acc, extra))
    return rows


def odometry_row(name: str, scans: list[LaserScan]) -> Row | None:
    if not all(s.odom is not None for s in scans):
        return None
    acc, extra = _accuracy(name, scans, [s.odom for s in scans if s.odom is not None])
    return Row(name, "raw odometry", len(scans), 0.0, accuracy=acc, extra=extra)


def _fmt(v: float, spec: str) -> str:
    return format(v, spec) if math.isfinite(v) else "–"


def markdown(rows: list[Row], command: str) -> str:
    out = [
        "Every real 2D log of `../shared/data/lidar2d/` through `lidarslam.slam2d.Slam2D` with its default config "
        "(the same for every log). Wall time is the pipeline alone, reading excluded; the real-time factor (RTF) is "
        "the log's duration over it, by wall clock and by CPU time (the machine is shared by several processes, "
        "so wall time moves with its load). Peers run in the same process on the same scans.",
        "",
        "| log | method | scans | wall s | CPU s | RTF wall | RTF CPU | keyframes | closures acc / rej | accuracy |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r.log} | {r.method} | {r.scans} | {_fmt(r.wall_s, '.2f')} | {_fmt(r.cpu_s, '.2f')} | "
            f"{_fmt(r.rtf, '.0f')} | {_fmt(r.rtf_cpu, '.0f')} | {r.keyframes if r.keyframes is not None else ''} | "
            f"{r.closures} | {r.accuracy} |"
        )
    t, rr = CARTOGRAPHER["trans"], CARTOGRAPHER["rot"]
    out += [
        f"| mit-csail | Cartographer (published, Hess et al. 2016, 6-core Xeon) | 1988 | 35 | | 12 | | | | "
        f"{t[0]} ± {t[1]} m, {rr[0]} ± {rr[1]}° |",
        "",
        "mit-csail accuracy is the relation metric of Kümmerle et al. (2009) over the 1172 relations of "
        "`mit-csail.relations` (mean ± std of translational and rotational error); radish logs: ATE after SE(2) "
        "alignment against their SLAM-corrected FLASER poses, paired by scan index (their stamps are 0 or coarse). "
        "Beware: the odometry fields of the radish-corrected logs hold the corrected poses too, so the pipeline's "
        "odometry input there is the reference itself and their ATE measures how far scan matching moves away "
        "from a perfect prior (and the closures); without that odometry the pipeline loses track on these sparse "
        "logs (1-3 m between scans, no usable stamps for a motion model).",
        "",
        f"Command: `{command}`",
        "",
    ]
    for r in rows:
        check = r.extra.get("closure_check")
        if not check:
            continue
        closures = check["closures"]
        spanning = [c for c in closures if c["kind"] == "spanning"]
        worst_rot = max((c["max_rot_deg"] or 0.0) for c in closures) if closures else 0.0
        worst_chi2 = max(c["chi2_final"] for c in closures) if closures else 0.0
        out += [
            f"Closure check ({r.log}): each of the {len(closures)} accepted closures against the relations "
            f"around its two scans ({len(spanning)} have relations spanning it, ends within 10 scans of both): "
            f"worst {check['worst_trans_m']} m / {worst_rot}° (a false closure shows as decimetres); chi² of "
            f"every closure against the refined graph at most {worst_chi2} (gate 16).",
            "",
        ]
    for r in rows:
        audit = r.extra.get("relations_audit")
        if not audit:
            continue
        sh, lo, lat, tri = audit["short"], audit["long"], audit["lattice_floor"], audit["triangles"]
        out += [
            f"Relations audit ({r.log}): relations spanning ≤ {sh['span']} scans ({sh['n']}) "
            f"{sh['trans_m']:.4f} m / {sh['rot_deg']:.3f}°, longer ones ({lo['n']}) {lo['trans_m']:.4f} m / "
            f"{lo['rot_deg']:.3f}°. The reference itself: of the {sh['n']} short relations, {audit['on_lattice']} "
            f"differ from the log's odometry translation by a vector of a 5 cm grid ({audit['odometry_equal']} by "
            f"zero) and {audit['heading_lattice']} from its heading by steps of 0.25° (one common offset); our "
            f"short relative poses against the nearest point of that lattice around the odometry: "
            f"{lat['trans_m']:.4f} m / {lat['rot_deg']:.3f}° (the resolution floor of such a reference); "
            f"our heading falls in the reference's own 0.25° step for {audit['heading_steps_off'][0]} of them, "
            f"one step off for {audit['heading_steps_off'][1]}, two or more for {audit['heading_steps_off'][2]}; "
            f"the {tri['n']} relation triangles close to {tri['trans_m']:.4f} m / {tri['rot_deg']:.3f}°.",
            "",
        ]
    return "\n".join(out)


def write_docs(section: str) -> None:
    replace_section(ROOT / "docs" / "BENCHMARKS.md", "## 2D SLAM", section)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-peers", action="store_true")
    parser.add_argument("--only", action="append", help="log name(s) from the table (repeatable)")
    parser.add_argument("--write-docs", action="store_true", help="replace the '## 2D SLAM' section of BENCHMARKS.md")
    parser.add_argument("--json", type=Path, help="also write every row as JSON here")
    args = parser.parse_args()
    if not DATA.exists():
        print(f"real data not available: {DATA} is absent", file=sys.stderr)
        return 1
    rows: list[Row] = []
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
            rows.append(Row(name, "lidarslam slam2d", 0, float("nan"), accuracy=f"unreadable: {err}"))
            continue
        row, _ = run_ours(name, scans)
        rows.append(row)
        print(f"{name}: {row.scans} scans {row.wall_s:.1f} s wall {row.cpu_s:.1f} s CPU, RTF {row.rtf:.0f} "
              f"(CPU {row.rtf_cpu:.0f}), closures {row.closures}, {row.accuracy}", flush=True)  # fmt: skip
        if name == "mit-csail":
            odo = odometry_row(name, scans)
            if odo is not None:
                rows.append(odo)
            if not args.no_peers:
                for peer in run_peers(name, scans):
                    rows.append(peer)
                    print(f"  {peer.method}: {peer.wall_s:.1f} s, {peer.accuracy}", flush=True)
    command = "python benchmarks/bench_slam2d.py" + (" --no-peers" if args.no_peers else "") + " --write-docs"
    section = markdown(rows, command)
    print(section)
    if args.write_docs:
        write_docs(section)
    if args.json:
        args.json.write_text(json.dumps([r.__dict__ | {"extra": r.extra} for r in rows], indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
