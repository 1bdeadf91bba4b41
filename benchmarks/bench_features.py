"""Time and accuracy of the feature pipeline alone: extraction of both scans + matching, per sensor.

    .venv/bin/python benchmarks/bench_features.py [--pairs 30] [--json]

Simulated office scans (SICK LMS 361 beams, Hokuyo URG 682, RPLIDAR A2 800 with 1 % noise) and real
consecutive pairs of the SLAM-corrected radish logs in ../shared/data/lidar2d (skipped when absent; their
reference poses are good to a few cm, so success there is capped), from the bench's perturbed guess
(+-0.1 m per axis, +-5 deg). Each pair is timed as the best of three runs of ``match_scans_features``
(extraction of both scans included), and each stage too; the table gives the medians over pairs.

Two reference-independent figures say how much of a real log's failure is the matcher's: ``same`` is the
fraction of pairs whose result from the perturbed guess equals (within 1 cm / 0.2 deg) the result started
at the reference pose itself (the guess's offset did not change the answer), and ``ceiling`` is the success
rate of that reference-started match (what the reference's own error leaves reachable).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lidarslam.geometry import SE2
from lidarslam.scan2d.feature_matcher import match_features, match_scans_features, warm_up
from lidarslam.scan2d.features import extract_features
from lidarslam.types import LaserScan

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "lidar2d"
REAL = {
    "csail-corrected": DATA / "radish-corrected" / "csail-corrected.log.gz",
    "freiburg-101": DATA / "radish-corrected" / "freiburg-101-corrected.log.gz",
    "orebro-corrected": DATA / "radish-corrected" / "orebro-corrected.log.gz",
    "edmonton-corrected": DATA / "radish-corrected" / "edmonton-corrected.log.gz",
}


def simulated(sensor_name: str, count: int) -> list[LaserScan]:
    from lidarslam.sim import sensors, simulate_scan, worlds

    rng = np.random.default_rng(0)
    sensor = sensors.ALL[sensor_name]
    return [simulate_scan(worlds.office(), sensor, p, rng) for p in worlds.office_path(count)]


def real(path: Path, count: int, start: int = 0) -> list[LaserScan]:
    from lidarslam.io.registry import iter_scans

    out: list[LaserScan] = []
    for i, scan in enumerate(iter_scans(path)):
        if i >= start:
            out.append(scan)
        if len(out) >= count:
            break
    return out


def pose_of(scan: LaserScan) -> SE2:
    base = scan.pose or scan.odom
    assert base is not None
    return base @ scan.T_base_laser


def run(name: str, scans: Sequence[LaserScan], seed: int = 0) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    total, extract, matching, t_err, r_err, same, from_ref = [], [], [], [], [], [], []
    warm_up()  # load (or compile) the kernels before timing
    for a, b in itertools.pairwise(scans):
        truth = pose_of(a).inverse() @ pose_of(b)
        guess = SE2(truth.x + rng.uniform(-0.1, 0.1), truth.y + rng.uniform(-0.1, 0.1),
                    truth.theta + math.radians(rng.uniform(-5.0, 5.0)))  # fmt: skip
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            res = match_scans_features(a, b, guess)
            best = min(best, time.perf_counter() - t0)
        total.append(best)
        best_extract = best_match = math.inf
        for _ in range(3):  # the stages, best of three too
            t0 = time.perf_counter()
            fa, fb = extract_features(a), extract_features(b)
            t1 = time.perf_counter()
            match_features(fa, fb, guess)
            best_extract, best_match = min(best_extract, t1 - t0), min(best_match, time.perf_counter() - t1)
        extract.append(best_extract)
        matching.append(best_match)
        e = res.T_ref_cur.inverse() @ truth
        t_err.append(math.hypot(e.x, e.y))
        r_err.append(abs(math.degrees(e.theta)))
        anchor = match_scans_features(a, b, truth).T_ref_cur  # untimed: started at the reference itself
        d, e0 = res.T_ref_cur.inverse() @ anchor, anchor.inverse() @ truth
        same.append(math.hypot(d.x, d.y) < 0.01 and abs(math.degrees(d.theta)) < 0.2)
        from_ref.append(math.hypot(e0.x, e0.y) < 0.05 and abs(math.degrees(e0.theta)) < 1.0)
    te, re = np.array(t_err), np.array(r_err)
    return {
        "data": name, "pairs": len(total), "beams": scans[0].beam_count,
        "median_ms": 1e3 * float(np.median(total)), "p90_ms": 1e3 * float(np.percentile(total, 90)),
        "extract_both_ms": 1e3 * float(np.median(extract)), "match_ms": 1e3 * float(np.median(matching)),
        "median_trans_err_m": float(np.median(te)), "median_rot_err_deg": float(np.median(re)),
        "success_rate": float(np.mean((te < 0.05) & (re < 1.0))),
        "same_as_from_reference": float(np.mean(same)), "success_from_reference": float(np.mean(from_ref)),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=30)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = [run(f"sim:{s}", simulated(s, args.pairs + 1)) for s in ("sick_lms", "hokuyo_urg", "rplidar_a2")]
    rows += [run(name, real(path, args.pairs + 1)) for name, path in REAL.items() if path.exists()]
    if args.json:
        for row in rows:
            print(json.dumps(row))
        return
    print(f"{'data':18s} {'beams':>5s} {'med ms':>7s} {'p90 ms':>7s} {'extr2':>6s} {'match':>6s} "
          f"{'err cm':>7s} {'err deg':>7s} {'succ':>5s} {'same':>5s} {'ceil':>5s}")  # fmt: skip
    for r in rows:
        print(f"{r['data']!s:18s} {r['beams']!s:>5s} {r['median_ms']:7.3f} {r['p90_ms']:7.3f} "
              f"{r['extract_both_ms']:6.3f} {r['match_ms']:6.3f} {100 * r['median_trans_err_m']:7.2f} "  # type: ignore[operator]
              f"{r['median_rot_err_deg']:7.3f} {r['success_rate']:5.2f} {r['same_as_from_reference']:5.2f} "
              f"{r['success_from_reference']:5.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
