"""Audit of the mit-csail relations: where independent scan matchers agree with each other but not with them.

    .venv/bin/python benchmarks/audit_relations.py [TRAJECTORY.tum] [--json]

Without a trajectory the SLAM pipeline runs first (default config, ~10 s). For every short relation (the two
scans less than 2 s apart, 1044 of 1172) the two scans are matched pairwise by PL-ICP and by the feature
matcher, once started from the SLAM trajectory's relative pose and once started *at the relation itself*, and
every estimate is scored against the relation with the Kümmerle metric. If the relations were the scans' best
alignment, matchers started at them would stay there; the table shows how far they move away, and how the
errors of independent estimates compare with their disagreement among themselves.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = (ROOT / ".." / "shared" / "data" / "lidar2d" / "mit-csail").resolve()

from lidarslam.eval.relations import read_relations  # noqa: E402
from lidarslam.geometry import SE2  # noqa: E402
from lidarslam.geometry.trajectory import Trajectory  # noqa: E402
from lidarslam.io.registry import read_scans  # noqa: E402
from lidarslam.io.tum import read_tum  # noqa: E402
from lidarslam.scan2d.matcher import match  # noqa: E402

SHORT_S = 2.0


def _errors(a: list[SE2], b: list[SE2]) -> tuple[np.ndarray, np.ndarray]:
    """Kümmerle errors between two lists of relative poses: translation (m), |rotation| (deg)."""
    e = [x.inverse() @ y for x, y in zip(a, b, strict=True)]
    return np.array([d.translation_norm for d in e]), np.degrees(np.abs([d.theta for d in e]))


def _slam_trajectory(log: Path) -> Trajectory:
    from lidarslam.slam2d import Slam2D

    slam = Slam2D()
    for scan in read_scans(log):
        slam.add_scan(scan)
    slam.finish()
    return slam.trajectory()


def audit(trajectory: Trajectory) -> dict[str, dict[str, float]]:
    scans = read_scans(DATA / "mit-csail.clf")
    relations = read_relations(DATA / "mit-csail.relations")
    stamps = np.array([s.stamp for s in scans])
    poses = trajectory.to_se2()
    nearest = lambda t: int(np.argmin(np.abs(trajectory.stamps - t)))  # noqa: E731
    ref: list[SE2] = []
    est: dict[str, list[SE2]] = {"slam": [], "plicp": [], "features": [], "plicp from relation": [],
                                 "features from relation": []}  # fmt: skip
    for t1, t2, rel in zip(relations.t1, relations.t2, relations.poses, strict=True):
        if t2 - t1 > SHORT_S:
            continue
        a, b = scans[int(np.argmin(np.abs(stamps - t1)))], scans[int(np.argmin(np.abs(stamps - t2)))]
        ours = poses[nearest(t1)].between(poses[nearest(t2)])
        ref.append(rel)
        est["slam"].append(ours)
        for method in ("plicp", "features"):
            est[method].append(match(a, b, method=method, initial=ours).T_ref_cur)
            est[f"{method} from relation"].append(match(a, b, method=method, initial=rel).T_ref_cur)
    rows: dict[str, dict[str, float]] = {}
    for name, values in est.items():
        t, r = _errors(ref, values)
        rows[f"{name} vs relations"] = {"trans_mean_m": float(t.mean()), "rot_mean_deg": float(r.mean())}
    for x, y in (("slam", "plicp"), ("slam", "features"), ("plicp", "features")):
        t, r = _errors(est[x], est[y])
        rows[f"{x} vs {y}"] = {"trans_mean_m": float(t.mean()), "rot_mean_deg": float(r.mean())}
    t, r = _errors(est["plicp from relation"], est["plicp"])
    rows["plicp from relation vs plicp from slam"] = {"trans_mean_m": float(t.mean()), "rot_mean_deg": float(r.mean())}
    t, r = _errors(ref, est["plicp from relation"])
    moved = (t > 0.02) | (r > 0.25)
    rows["relations a matcher started at leaves by > 2 cm or 0.25°"] = {
        "fraction": float(moved.mean()), "count": float(moved.sum()), "of": float(len(ref)),
    }  # fmt: skip
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("trajectory", nargs="?", type=Path, help="TUM trajectory of mit-csail (default: run SLAM)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if not (DATA / "mit-csail.relations").exists():
        sys.exit(f"{DATA}: mit-csail log and relations not found")
    trajectory = read_tum(args.trajectory) if args.trajectory else _slam_trajectory(DATA / "mit-csail.clf")
    rows = audit(trajectory)
    if args.json:
        print(json.dumps(rows))
        return
    print("| short relations (< 2 s) | translation (m) | rotation (deg) |\n|---|---:|---:|")
    for name, row in rows.items():
        if "fraction" in row:
            print(f"| {name} | {int(row['count'])} of {int(row['of'])} ({100 * row['fraction']:.1f} %) | |")
        else:
            print(f"| {name} | {row['trans_mean_m']:.4f} | {row['rot_mean_deg']:.3f} |")


if __name__ == "__main__":
    main()
