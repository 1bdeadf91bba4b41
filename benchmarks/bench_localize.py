"""Global localization in a saved 2D map (issue 18): found from anywhere, never a confident wrong pose.

    .venv/bin/python benchmarks/bench_localize.py --starts 200 --write-docs   # rewrites '## 2D localization'
    .venv/bin/python benchmarks/bench_localize.py --logs orebro --starts 20   # prints only
    .venv/bin/python benchmarks/bench_localize.py --starts 200 --jobs 2 --write-docs   # two logs at a time

For every radish log and mit-csail in ../shared/data/lidar2d: the map is `Slam2D`'s (default config, the
log's odometry) from the whole log; then from ``--starts`` random scans of the same log, each scan's ranges
perturbed (1 cm + 0.5 % of the range, Gaussian) and 10 % of its beams dropped, `Localizer` runs without an
initial pose for up to 10 scans. A localization is correct within 0.10 m / 2 deg of the map's own pose of that
scan (its fit started from the run's own pose of it: where the run's pose and its map disagree, by up to 19 cm
on mit-csail, the map's pose is the one to find) or of the run's pose itself, false beyond both; the largest
distance to the run's pose is reported too. Once
localized, the next 20 scans are tracked. Times are per scan on this machine; real-time factor = the log's
median scan period / the median time per tracked scan. Each map is drawn with its starts coloured by outcome.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from docsections import replace_section  # noqa: E402
from lidarslam.geometry import SE2  # noqa: E402
from lidarslam.io.registry import read_scans  # noqa: E402
from lidarslam.slam2d import Slam2D  # noqa: E402
from lidarslam.slam2d.localize import Localizer  # noqa: E402
from lidarslam.slam2d.localmap import scan_points  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "lidar2d"
DOC = ROOT / "docs" / "BENCHMARKS.md"
IMG = ROOT / "docs" / "img" / "localize"
LOGS = {
    "mit-csail": DATA / "mit-csail" / "mit-csail.clf",
    **{name: DATA / "radish-corrected" / f"{name}-corrected.log.gz"
       for name in ("aces", "csail", "edmonton", "fhw", "freiburg-079", "freiburg-101", "intel", "orebro")},
}  # fmt: skip
MAX_SCANS = 10
TRACK_SCANS = 20


def perturbed_points(scan, rng: np.random.Generator) -> np.ndarray:  # type: ignore[no-untyped-def]
    r = scan.ranges + rng.normal(0.0, 1.0, scan.ranges.size) * (0.01 + 0.005 * np.nan_to_num(scan.ranges))
    r[rng.random(r.size) < 0.1] = np.nan
    return scan_points(replace(scan, ranges=r), 0.05, 40.0)


def map_pose(template: Localizer, points: np.ndarray, run_pose: SE2) -> SE2:
    """The scan's pose in the map: its point-to-line fit to the map started from the run's own pose of it, at
    most 0.3 m away (where the run's pose and its map disagree, on mit-csail's scans 1590-1597 by 8-19 cm, the
    map's pose is the one to find); the run's pose where that fit fails."""
    fit = template.fit(points, run_pose)
    return fit[0] if fit is not None else run_pose


def mapped(name: str, path: Path, cache: Path | None) -> tuple[list, object, list[SE2], float]:  # type: ignore[type-arg]
    """The log's scans, `Slam2D`'s saved map and poses of it, and the seconds the mapping took (read back from
    ``cache`` when it holds them: the mapping is deterministic, a replay of a few starts need not repeat it)."""
    scans = list(read_scans(path))
    stored = cache / f"{name}.pkl" if cache is not None else None
    if stored is not None and stored.exists():
        saved, poses, map_s = pickle.loads(stored.read_bytes())
        return scans, saved, poses, map_s
    t0 = time.perf_counter()
    slam = Slam2D()
    for s in scans:
        slam.add_scan(s)
    slam.finish()
    map_s = time.perf_counter() - t0
    saved, poses = slam.saved_map(), slam.poses()
    if stored is not None:
        stored.parent.mkdir(parents=True, exist_ok=True)
        stored.write_bytes(pickle.dumps((saved, poses, map_s)))
    return scans, saved, poses, map_s


def run_log(
    name: str, path: Path, starts: int, seed: int, pictures: Path | None = None, only: list[int] | None = None,
    cache: Path | None = None,
) -> dict[str, object]:  # fmt: skip
    """``starts`` random starts on the log (``only``: those of them, by their index in the draw, each replayed
    exactly as in the whole run: a start's perturbations come from its own generator, seeded by seed and index)."""
    scans, saved, poses, map_s = mapped(name, path, cache)
    template = Localizer.in_map(saved)  # type: ignore[arg-type]
    world = template.map_points
    stamps = np.array([s.stamp for s in scans])
    span = float(stamps[-1] - stamps[0]) / max(len(scans) - 1, 1)
    period = span if span > 0.01 else None  # the radish logs' stamps are not the recording's
    drawn = np.random.default_rng(seed).integers(0, len(scans) - MAX_SCANS - TRACK_SCANS, starts)
    outcomes: list[dict[str, object]] = []
    global_ms: list[float] = []
    track_ms: list[float] = []
    track_err: list[float] = []
    for index in only if only is not None else range(starts):
        start = int(drawn[index])
        rng = np.random.default_rng([seed, index])
        localizer = template.fresh()
        found = None
        reasons: list[str] = []
        for k in range(start, start + MAX_SCANS):
            t = time.perf_counter()
            res = localizer.localize(perturbed_points(scans[k], rng), scans[k].odom)
            global_ms.append(1000.0 * (time.perf_counter() - t))
            reasons.append(res.reason or res.status)
            if res.pose is not None:
                truth = map_pose(template, perturbed_points(scans[k], rng), poses[k])
                e, e_run = truth.between(res.pose), poses[k].between(res.pose)
                found = (k - start + 1, e.translation_norm, abs(float(np.degrees(e.theta))),
                         e_run.translation_norm, abs(float(np.degrees(e_run.theta))))  # fmt: skip
                break
        row: dict[str, object] = {"index": index, "start": start, "xy": [poses[start].x, poses[start].y]}
        if found is None:
            row["outcome"] = "none"
        else:
            row.update(scans_needed=found[0], error_m=found[1], error_deg=found[2], error_run_m=found[3])
            near_map, near_run = found[1] <= 0.10 and found[2] <= 2.0, found[3] <= 0.10 and found[4] <= 2.0
            row["outcome"] = "correct" if near_map or near_run else "false"
            for j in range(k + 1, k + 1 + TRACK_SCANS):
                t = time.perf_counter()
                res = localizer.localize(perturbed_points(scans[j], rng), scans[j].odom)
                track_ms.append(1000.0 * (time.perf_counter() - t))
                if res.pose is not None and res.status == "tracked":
                    track_err.append(poses[j].between(res.pose).translation_norm)
        row["reasons"] = reasons
        outcomes.append(row)
    starts = len(outcomes)
    correct = [o for o in outcomes if o["outcome"] == "correct"]
    if pictures is not None:
        draw(pictures, name, world.points, outcomes)
    track_med = float(np.median(track_ms)) if track_ms else float("nan")
    return {
        "log": name, "scans": len(scans), "map_s": map_s, "map_points": world.size, "starts": starts,
        "correct": len(correct), "false": sum(o["outcome"] == "false" for o in outcomes),
        "none": sum(o["outcome"] == "none" for o in outcomes),
        "scans_needed_median": float(np.median([o["scans_needed"] for o in correct])) if correct else None,
        "error_cm_median": 100.0 * float(np.median([o["error_m"] for o in correct])) if correct else None,
        "error_deg_median": float(np.median([o["error_deg"] for o in correct])) if correct else None,
        "error_run_cm_max": 100.0 * max(o["error_run_m"] for o in outcomes if "error_run_m" in o)
        if any("error_run_m" in o for o in outcomes) else None,
        "global_ms_median": float(np.median(global_ms)), "global_ms_max": float(np.max(global_ms)),
        "track_ms_median": track_med,
        "track_error_cm_median": 100.0 * float(np.median(track_err)) if track_err else None,
        "rtf_tracked": period * 1000.0 / track_med if (track_ms and period) else None, "outcomes": outcomes,
    }  # fmt: skip


def draw(folder: Path, name: str, points: np.ndarray, outcomes: list[dict[str, object]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.scatter(points[:, 0], points[:, 1], s=0.2, c="0.4", linewidths=0)
    for outcome, colour in (("correct", "tab:green"), ("none", "tab:orange"), ("false", "tab:red")):
        xy = np.array([o["xy"] for o in outcomes if o["outcome"] == outcome]).reshape(-1, 2)
        ax.scatter(xy[:, 0], xy[:, 1], s=12, c=colour, label=f"{outcome} ({len(xy)})")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=7)
    ax.set_title(f"{name}: global localization starts")
    fig.savefig(folder / f"{name}.png", dpi=80, bbox_inches="tight")
    plt.close(fig)


def render(rows: list[dict[str, object]], command: str) -> str:
    def f(v: object, fmt: str) -> str:
        return "–" if v is None else format(v, fmt)

    lines = [
        "Global localization in a map made by `lidarslam.slam2d.Slam2D` from the same log (issue 18; "
        "`lidarslam.slam2d.localize.Localizer`): random start scans, ranges perturbed by 1 cm + 0.5 % and 10 % of "
        "the beams dropped, no initial pose, up to 10 scans; correct within 0.10 m / 2° of the map's pose of the "
        "scan (its fit from the run's own pose) or of the run's pose. Tracking: the 20 scans after the fix. "
        "RTF: the log's scan period "
        "(from its stamps; the radish logs' are not the recording's) over the median tracked scan.",
        "",
        f"Command: `{command}`",
        "",
        "| log | scans | starts | correct | false | not localized | scans to fix (median) | error cm / ° (median) "
        "| max cm from the run's pose | ms per scan until the fix, median / max | tracked ms median | tracked error cm "
        "| RTF tracked | map s |",
        "|---|---:|---:|---:|---:|---:|---:|---|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['log']} | {r['scans']} | {r['starts']} | {r['correct']} ({100 * r['correct'] / r['starts']:.0f} %) "  # type: ignore[operator]
            f"| {r['false']} | {r['none']} | {f(r['scans_needed_median'], '.0f')} "
            f"| {f(r['error_cm_median'], '.1f')} / {f(r['error_deg_median'], '.2f')} "
            f"| {f(r['error_run_cm_max'], '.1f')} "
            f"| {r['global_ms_median']:.0f} / {r['global_ms_max']:.0f} | {r['track_ms_median']:.1f} "
            f"| {f(r['track_error_cm_median'], '.1f')} | {f(r['rtf_tracked'], '.0f')} | {r['map_s']:.1f} |"
        )
    lines += ["", "Starts on each map (green correct, orange not localized within 10 scans, red false):", ""]
    lines += [f"![{r['log']}](img/localize/{r['log']}.png)" for r in rows]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", default=",".join(LOGS), help="comma-separated log names")
    ap.add_argument("--starts", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--write-docs", action="store_true",
                    help="replace '## 2D localization' in docs/BENCHMARKS.md, draw docs/img/localize/, save "
                         "benchmarks/results/localize.json")  # fmt: skip
    ap.add_argument("--pictures", type=Path, help="draw the starts on each map into this folder")
    ap.add_argument("--jobs", type=int, default=1, help="logs run in this many processes at once (times get noisier)")
    ap.add_argument("--only", help="comma-separated start indices (0 .. starts-1, the order of the draw): replay "
                    "those starts alone, each exactly as in the whole run")
    ap.add_argument("--json", type=Path, help="write every log's row, its per-start outcomes too, to this file")
    ap.add_argument("--map-cache", type=Path, help="keep each log's map in this folder and read it back from there")
    args = ap.parse_args()
    names = []
    for name in args.logs.split(","):
        if LOGS[name].exists():
            names.append(name)
        else:
            print(f"{name}: {LOGS[name]} missing, skipped")
    pictures = IMG if args.write_docs else args.pictures
    only = [int(i) for i in args.only.split(",")] if args.only else None
    jobs = [(n, LOGS[n], args.starts, args.seed, pictures, only, args.map_cache) for n in names]
    with ProcessPoolExecutor(max(1, args.jobs)) as pool:
        futures = [pool.submit(run_log, *job) for job in jobs]
        rows = []
        for future in futures:
            rows.append(future.result())
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "outcomes"}), flush=True)
            if args.json is not None:  # log by log: a long run's finished logs can be read while it goes on
                args.json.write_text(json.dumps(rows, indent=1) + "\n")
    command = "python benchmarks/bench_localize.py " + " ".join(sys.argv[1:])
    if args.write_docs:  # a partial or trial run leaves the recorded results alone
        (ROOT / "benchmarks" / "results").mkdir(exist_ok=True)
        (ROOT / "benchmarks" / "results" / "localize.json").write_text(json.dumps(rows, indent=1) + "\n")
        replace_section(DOC, "## 2D localization", render(rows, command))
    else:
        print(render(rows, command))


if __name__ == "__main__":
    main()
