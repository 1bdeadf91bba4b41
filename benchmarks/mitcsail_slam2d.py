"""mit-csail diagnostics of a lidarslam.slam2d run, for ``bench_slam2d.py``: every accepted closure against the
relations around it, and what the relations are made of (their lattice, their span, their triangles)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from lidarslam.eval.relations import read_relations, relation_errors
from lidarslam.geometry import SE2
from lidarslam.slam2d import Slam2D
from lidarslam.types import LaserScan

RELATIONS = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "lidar2d" / "mit-csail"
             / "mit-csail.relations").resolve()  # fmt: skip


def closure_check(slam: Slam2D, window: int = 10) -> dict[str, Any]:
    """Every accepted closure of a mit-csail run against the relations around it.

    For closure scans (a, b): the relations with one end within ``window`` scans of a and the other within
    ``window`` of b (they span the closure), else those with an end near a or b; their largest errors
    (a wrong closure shows as decimetres), and the closure's chi² against the refined graph.
    """
    r = relation_errors(slam.trajectory(), read_relations(RELATIONS))
    stamps = np.array(slam.scan_stamps)
    rel = read_relations(RELATIONS)
    i1 = np.searchsorted(stamps, rel.t1 - 1e-3)
    i2 = np.searchsorted(stamps, rel.t2 - 1e-3)
    out: list[dict[str, Any]] = []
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
    rel = read_relations(RELATIONS)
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
