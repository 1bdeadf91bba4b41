"""Two sessions of one place in 2D (issue 18): the second half of a log localized in, and continuing, the first's map.

    .venv/bin/python benchmarks/bench_sessions2d.py --write-docs   # rewrites '## 2D multi-session' in BENCHMARKS.md
    .venv/bin/python benchmarks/bench_sessions2d.py --logs orebro  # prints only

For mit-csail and every radish log in ../shared/data/lidar2d, with `Slam2D`'s defaults: the map of the log's first
half (`SavedMap2D`), then the second half (1) localized in it without an initial pose (`Localizer`, the map left
unchanged) and (2) continued into it (`Continuation`, as `lidarslam slam2d --continue`). Scored on the second half
only, against the single run over the whole log on the same scans: mit-csail by its relations with both ends in the
second half; the radish logs by ATE (SE(2)-aligned, paired by scan index) against their corrected poses. A
localized scan counts when its status is "global" or "tracked" (the second half also goes where the first half did
not map: those scans cannot be localized). Each continued map is drawn beside the single run's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_localize import LOGS  # noqa: E402
from docsections import replace_section  # noqa: E402
from lidarslam.eval.relations import Relations, read_relations, relation_errors  # noqa: E402
from lidarslam.eval.trajectory import ate  # noqa: E402
from lidarslam.geometry import SE2  # noqa: E402
from lidarslam.geometry.trajectory import Trajectory  # noqa: E402
from lidarslam.io.registry import read_scans  # noqa: E402
from lidarslam.slam2d import Slam2D  # noqa: E402
from lidarslam.slam2d.continuation import Continuation  # noqa: E402
from lidarslam.slam2d.localize import Localizer  # noqa: E402
from lidarslam.slam2d.localmap import scan_points  # noqa: E402

DOC = ROOT / "docs" / "BENCHMARKS.md"
IMG = ROOT / "docs" / "img" / "sessions2d"
RELATIONS = LOGS["mit-csail"].with_suffix(".relations")


def score(name: str, index: np.ndarray, poses: list[SE2], stamps: np.ndarray, refs: list[SE2] | None) -> dict:  # type: ignore[type-arg]
    """mit-csail: relations with both ends among ``index``'s scans; else ATE rmse / max against ``refs``."""
    if refs is None:
        rel = read_relations(RELATIONS)
        lo, hi = stamps[index].min(), stamps[index].max()
        keep = (np.minimum(rel.t1, rel.t2) >= lo) & (np.maximum(rel.t1, rel.t2) <= hi)
        subset = Relations(rel.t1[keep], rel.t2[keep], [p for p, k in zip(rel.poses, keep, strict=True) if k])
        e = relation_errors(Trajectory.from_se2(stamps[index], poses), subset)
        return {"rel_m": e.trans_mean_m, "rel_deg": e.rot_mean_deg, "relations": e.used, "missing": e.missing}
    a = ate(Trajectory.from_se2(index.astype(float), poses),
            Trajectory.from_se2(index.astype(float), [refs[i] for i in index]), alignment="se2")  # fmt: skip
    return {"ate_m": a.rmse_m, "ate_max_m": a.max_m}


def run_log(name: str, path: Path) -> dict[str, object]:
    scans = list(read_scans(path))
    half = len(scans) // 2
    stamps = np.array([s.stamp for s in scans]) if name == "mit-csail" else np.arange(len(scans), dtype=float)
    refs = None if name == "mit-csail" else [s.pose for s in scans]
    second = np.arange(half, len(scans))
    t = time.perf_counter()
    single = Slam2D()
    for s in scans:
        single.add_scan(s)
    single.finish()
    single_s = time.perf_counter() - t
    first = Slam2D()
    for s in scans[:half]:
        first.add_scan(s)
    first.finish()
    saved = first.saved_map()
    # (1) localized in the first half's map
    fc = first.config.frontend
    localizer = Localizer.in_map(saved)
    found, ms = [], []
    for k in second:
        t = time.perf_counter()
        res = localizer.localize(scan_points(scans[k], fc.min_range_m, fc.max_range_m), scans[k].odom)
        ms.append(1000.0 * (time.perf_counter() - t))
        if res.pose is not None and res.status in ("global", "tracked"):
            found.append((int(k), res.pose))
    localized = np.array([k for k, _ in found], dtype=np.int64)
    loc, single_on_localized = {}, {}
    if len(found) > 2:
        loc = score(name, localized, [p for _, p in found], stamps, refs)
        single_on_localized = score(name, localized, [single.poses()[k] for k in localized], stamps, refs)
    # (2) continued into it
    t = time.perf_counter()
    run = Continuation(saved)
    for s in scans[half:]:
        run.add_scan(s)
    continued = run.finish()
    continue_s = time.perf_counter() - t
    placed = second[len(second) - len(continued.poses()):]
    cont = score(name, placed, continued.poses(), stamps, refs)
    alone = score(name, placed, [single.poses()[k] for k in placed], stamps, refs)
    m = continued.metrics_dict()
    draw(name, single, continued, first)
    return {
        "log": name, "scans": len(scans), "first_half": half, "single_s": single_s,
        "localized": len(found), "second_half": len(second), "localize_ms_median": float(np.median(ms)),
        "localized_score": loc, "single_on_localized": single_on_localized,
        "continued": cont, "single": alone, "continue_s": continue_s, "unplaced": len(run.unplaced),
        "map_keyframes": m["map_keyframes"], "keyframes": m["keyframes"],
        "closures": [m["closures_accepted"], m["closures_rejected"]],
        "closures_single": [single.metrics.closures_accepted, single.metrics.closures_rejected],
    }  # fmt: skip


def draw(name: str, single: Slam2D, continued: Slam2D, first: Slam2D) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    IMG.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    for ax, slam, title in ((axes[0], single, "one run over the whole log"),
                            (axes[1], continued, "first half, then the second half continued into it")):  # fmt: skip
        grid = slam.occupancy_grid()
        p = grid.probabilities()
        img = np.full(p.shape, 0.6)
        img[grid.observed() & (p < 0.35)] = 1.0
        img[p > 0.65] = 0.0
        h, w = p.shape
        x0, y0 = grid.origin
        ax.imshow(img, cmap="gray", origin="lower", vmin=0, vmax=1, interpolation="nearest",
                  extent=(x0, x0 + w * grid.resolution_m, y0, y0 + h * grid.resolution_m))  # fmt: skip
        ax.set_title(f"{name}: {title}", fontsize=9)
        ax.set_aspect("equal")
    xy = np.array([(p.x, p.y) for p in continued.poses()])
    axes[1].plot(xy[:, 0], xy[:, 1], lw=0.6, c="tab:red", label="second session")
    xy = np.array([(p.x, p.y) for p in first.poses()])
    axes[1].plot(xy[:, 0], xy[:, 1], lw=0.6, c="tab:blue", label="first session (as mapped)")
    axes[1].legend(loc="best", fontsize=7)
    fig.savefig(IMG / f"{name}.png", dpi=110, bbox_inches="tight")
    plt.close(fig)


def render(rows: list[dict], command: str) -> str:  # type: ignore[type-arg]
    def err(s: dict) -> str:  # type: ignore[type-arg]
        if not s:
            return "–"
        if "rel_m" in s:
            return f"{s['rel_m']:.4f} m, {s['rel_deg']:.3f}° ({s['relations']} relations)"
        return f"{s['ate_m']:.3f} / {s['ate_max_m']:.2f} m"

    lines = [
        "The second half of each log against the map of its first half (issue 18, multi-session): localized in it "
        "(`Localizer`, no initial pose, the map unchanged) and continued into it (`Continuation`, as `lidarslam "
        "slam2d --continue`), scored on the second half against the single run over the whole log on the same "
        "scans (mit-csail: the relations with both ends there; radish: ATE rmse / max after SE(2) alignment "
        "against the corrected poses). Defaults throughout.",
        "",
        f"Command: `{command}`",
        "",
        "| log | scans (first half) | localized in the first half's map | its error | single run, same scans "
        "| continued: error | single run, same scans | continued / single | closures acc / rej continued (single) "
        "| keyframes saved + new | localize ms/scan | continue s (single run s) |",
        "|---|---|---:|---|---|---|---|---:|---|---|---:|---|",
    ]
    for r in rows:
        c, s = r["continued"], r["single"]
        key = "rel_m" if "rel_m" in c else "ate_m"
        ratio = c[key] / s[key] if s[key] else float("nan")
        lines.append(
            f"| {r['log']} | {r['scans']} ({r['first_half']}) | {r['localized']} / {r['second_half']} "
            f"| {err(r['localized_score'])} | {err(r['single_on_localized'])} | {err(c)} | {err(s)} | {ratio:.2f} "
            f"| {r['closures'][0]} / {r['closures'][1]} ({r['closures_single'][0]} / {r['closures_single'][1]}) "
            f"| {r['map_keyframes']} + {r['keyframes'] - r['map_keyframes']} | {r['localize_ms_median']:.1f} "
            f"| {r['continue_s']:.1f} ({r['single_s']:.1f}) |"
        )
    lines += ["", "Each log's map: the single run (left), the two sessions (right; the first session's trajectory "
              "as it was mapped, the second's in the continued map):", ""]
    lines += [f"![{r['log']}](img/sessions2d/{r['log']}.png)" for r in rows]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", default=",".join(LOGS), help="comma-separated log names")
    ap.add_argument("--write-docs", action="store_true", help="replace '## 2D multi-session' in docs/BENCHMARKS.md")
    args = ap.parse_args()
    rows = []
    for name in args.logs.split(","):
        if not LOGS[name].exists():
            print(f"{name}: {LOGS[name]} missing, skipped")
            continue
        rows.append(run_log(name, LOGS[name]))
        print(json.dumps(rows[-1]), flush=True)
    (ROOT / "benchmarks" / "results").mkdir(exist_ok=True)
    (ROOT / "benchmarks" / "results" / "sessions2d.json").write_text(json.dumps(rows, indent=1) + "\n")
    command = "python benchmarks/bench_sessions2d.py " + " ".join(sys.argv[1:])
    if args.write_docs:
        replace_section(DOC, "## 2D multi-session", render(rows, command))
    else:
        print(render(rows, command))


if __name__ == "__main__":
    main()
