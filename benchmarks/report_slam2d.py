"""The markdown of ``bench_slam2d.py``: the table, issue 12's goals checked against it, and the map gallery."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lidarslam.geometry import SE2
from lidarslam.slam2d.grid import OccupancyGrid
from lidarslam.viz.map_gallery import MapPanel, plot_map_gallery

CARTOGRAPHER = {"trans": (0.0319, 0.0363), "rot": (0.369, 0.365)}
# Issue 12: with no odometry these must track (dense scans); the others are reported.
DENSE = {"mit-csail", "hokuyo-urg-mines", "sick-laserazos", "ydlidar-x4 193828", "ydlidar-x4 194250",
         "hokuyo-rosbag1", "radish freiburg-079"}  # fmt: skip
CONDITIONS = {"a": "odometry as logged", "b": "odometry degraded", "c": "no odometry"}
OURS, YAG, KISS = "lidarslam slam2d", "yag-slam (OpenKarto)", "KISS-ICP (2D odometry)"
ODOM, REF = "odometry input", "reference poses"


@dataclass
class Row:
    log: str
    condition: str  # "a", "b", "c", or "ref" for the map at the reference poses
    method: str
    scans: int
    wall_s: float = float("nan")
    cpu_s: float = float("nan")
    duration_s: float = float("nan")
    keyframes: int | None = None
    closures_accepted: int | None = None
    closures_rejected: int | None = None
    ate_ref: dict[str, float] | None = None  # against the radish corrected poses
    ate_ours_a: dict[str, float] | None = None  # against our condition-(a) trajectory (logs without reference)
    relations: dict[str, Any] | None = None  # mit-csail
    map: dict[str, Any] | None = None  # map_consistency summary
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    poses: list[SE2] | None = field(default=None, repr=False)

    @property
    def rtf(self) -> float:
        return self.duration_s / self.wall_s if self.wall_s > 0 else float("nan")

    def as_json(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "poses"}
        return d | {"rtf": self.rtf}


def _fmt(v: float | None, spec: str) -> str:
    return format(v, spec) if v is not None and math.isfinite(v) else "–"


def _cond(r: Row, seed: int) -> str:
    if r.condition == "b":
        return f"b (seed {seed})"
    if r.condition == "c":
        return "c (dense)" if r.log in DENSE else "c (sparse)"
    return r.condition


def _ate(a: dict[str, float] | None) -> str:
    return f"{a['rmse_m']:.3f} / {a['max_m']:.2f}" if a else ""


def _relations(r: Row) -> str:
    s = r.relations
    return f"{s['trans_mean_m']:.4f} m, {s['rot_mean_deg']:.3f}°" if s else ""


def _closures(r: Row) -> str:
    if r.closures_accepted is None:
        return ""
    return f"{r.closures_accepted} / {r.closures_rejected if r.closures_rejected is not None else '–'}"


def _map(r: Row) -> str:
    """The map-consistency cells of the table: walls median (p90) | hits kept | occupied | area."""
    if not r.map:
        return f"no map: {r.extra['map_error']} | | | " if r.extra.get("map_error") else " | | | "
    m = r.map
    return (f"{100 * m['wall_thickness_m']:.1f} ({100 * m['wall_thickness_p90_m']:.1f}) | "
            f"{_fmt(100 * m['hits_kept_share'], '.0f')} | {100 * m['occupied_share']:.2f} | "
            f"{m['observed_area_m2']:.0f}")  # fmt: skip


def table(rows: list[Row], seed: int) -> list[str]:
    out = [
        "| log | cond. | method | scans | wall s | CPU s | RTF | keyframes | closures acc / rej | ATE vs reference "
        "m rmse / max | ATE vs ours (a) m rmse / max | relations (mit-csail) | walls cm median (p90) | hits kept % "
        "| occupied % | area m² | note |",
        "|---|---|---|---:|---:|---:|---:|---:|---|---|---|---|---|---:|---:|---:|---|",
    ]
    for r in rows:
        timed = r.method not in (ODOM, REF, "–") and not r.note.startswith("failed")
        out.append(
            f"| {r.log} | {_cond(r, seed)} | {r.method} | {r.scans} | {_fmt(r.wall_s, '.2f') if timed else ''} | "
            f"{_fmt(r.cpu_s, '.2f') if timed else ''} | {_fmt(r.rtf, '.0f') if timed else ''} | "
            f"{r.keyframes if r.keyframes is not None else ''} | {_closures(r)} | {_ate(r.ate_ref)} | "
            f"{_ate(r.ate_ours_a)} | {_relations(r)} | {_map(r)} | {r.note.replace('|', '/')} |"
        )
    t, rr = CARTOGRAPHER["trans"], CARTOGRAPHER["rot"]
    if any(r.log == "mit-csail" for r in rows):
        out.append(f"| mit-csail | a | Cartographer (published, Hess et al. 2016, 6-core Xeon) | 1988 | 35 | | 12 "
                   f"| | | | | {t[0]} m, {rr[0]}° | | | | "
                   f"| mean of {t[0]} ± {t[1]} m, {rr[0]} ± {rr[1]}° |")  # fmt: skip
    return out


def _find(rows: list[Row], log: str, condition: str, method: str) -> Row | None:
    return next((r for r in rows if r.log == log and r.condition == condition and r.method == method), None)


def _verdict(ok: bool) -> str:
    return "met" if ok else "**NOT met**"


def goals(rows: list[Row], command_timing: dict[str, Any] | None = None) -> list[str]:
    """Issue 12's "What it must reach", each as met / NOT met with every row's figure; ``command_timing``: the
    whole ``lidarslam slam2d`` command's runs on mit-csail (bench_slam2d.time_command)."""
    radish = sorted({r.log for r in rows if r.log.startswith("radish")})
    out: list[str] = []

    def ate_goal(condition: str, limit: float) -> None:
        if not radish:
            return
        vals = [(log, (_find(rows, log, condition, OURS) or Row(log, condition, OURS, 0)).ate_ref) for log in radish]
        text = ", ".join(f"{log.removeprefix('radish ')} {a['rmse_m']:.3f}" if a else f"{log} not run"
                         for log, a in vals)  # fmt: skip
        ok = all(a is not None and a["rmse_m"] <= limit for _, a in vals)
        out.append(f"- ({condition}) ATE ≤ {limit:.2f} m rmse on every radish log: {_verdict(ok)} ({text} m)")
        if condition == "a":
            got = [a["rmse_m"] for _, a in vals if a]
            gm = math.exp(sum(math.log(max(v, 1e-9)) for v in got) / len(got)) if got else float("nan")
            ok = gm <= 0.05 and len(got) == len(vals)
            out.append(f"- (a) geometric mean of the radish ATE ≤ 0.05 m: {_verdict(ok)} "
                       f"({gm:.3f} m over {len(got)} logs)")  # fmt: skip

    def relations_goal(condition: str, trans: float, rot: float | None) -> None:
        r = _find(rows, "mit-csail", condition, OURS)
        if r is None:
            return
        s = r.relations or {}
        t, d = round(s.get("trans_mean_m", math.inf), 4), round(s.get("rot_mean_deg", math.inf), 3)
        ok = t <= trans and (rot is None or d <= rot)
        limit = f"{trans} m" + (f" / {rot}°" if rot is not None else "")
        out.append(f"- ({condition}) mit-csail relations ≤ {limit}: {_verdict(ok)} ({t:.4f} m / {d:.3f}°)")

    ate_goal("a", 0.10)
    if any(r.condition == "a" for r in rows):
        worse: list[tuple[str, float, float | None]] = []
        for log in [*radish, "mit-csail"]:
            ours, yag = _find(rows, log, "a", OURS), _find(rows, log, "a", YAG)
            if ours is None or yag is None:
                continue
            key = "rmse_m" if log != "mit-csail" else "trans_mean_m"
            mine = (ours.ate_ref if log != "mit-csail" else ours.relations) or {}
            theirs = (yag.ate_ref if log != "mit-csail" else yag.relations) or {}
            if key not in theirs:
                worse.append((log, mine.get(key, math.nan), None))
                continue
            worse.append((log, mine.get(key, math.inf), theirs[key]))
        if worse:
            ok = all(y is None or m <= y + 0.01 for _, m, y in worse)
            text = ", ".join(f"{log.removeprefix('radish ')} {m:.3f} vs {y:.3f}" if y is not None
                             else f"{log} yag-slam failed" for log, m, y in worse)  # fmt: skip
            out.append(f"- (a) never worse than yag-slam by more than 1 cm (ATE rmse; mit-csail: relations): "
                       f"{_verdict(ok)} (ours vs yag-slam, m: {text})")  # fmt: skip
    relations_goal("a", 0.0264, 0.316)
    ate_goal("b", 0.15)
    relations_goal("b", 0.03, None)
    relations_goal("c", 0.04, None)
    dense = [r for r in rows if r.method == OURS and r.condition == "c" and r.log in DENSE and r.map]
    if dense:
        parts = []
        for r in dense:
            a = r.ate_ref or r.ate_ours_a
            against = "" if a is None else (" against the reference" if r.ate_ref else " against ours (a)")
            parts.append(f"{r.log} {100 * (r.map or {})['wall_thickness_m']:.1f} cm"
                         + (f", ATE {a['rmse_m']:.2f} m{against}" if a else ""))  # fmt: skip
        out.append(f"- (c) every dense log's map with single, straight walls: judged in the gallery below "
                   f"(wall thickness median: {'; '.join(parts)})")  # fmt: skip
    mit = _find(rows, "mit-csail", "a", OURS)
    if mit is not None and command_timing is not None:
        rtf = mit.duration_s / command_timing["median_s"]
        runs = ", ".join(f"{s:.2f}" for s in command_timing["runs_s"])
        out.append(f"- ≥ 50× real time on mit-csail: {_verdict(rtf >= 50)} ({rtf:.0f}× for the whole `lidarslam "
                   f"slam2d` command, start-up to every output written: {command_timing['median_s']:.2f} s median "
                   f"of {runs} s wall for {mit.duration_s:.0f} s of data, run before the other logs; the pipeline "
                   f"alone in the table {mit.rtf:.0f}× by wall clock beside the peers)")  # fmt: skip
    elif mit is not None:
        out.append(f"- ≥ 50× real time on mit-csail: {_verdict(mit.rtf >= 50)} ({mit.rtf:.0f}× by wall clock, "
                   f"{mit.duration_s / mit.cpu_s:.0f}× by CPU; the pipeline alone, while the goal counts the whole "
                   f"`lidarslam slam2d` command: reading, grid and writing come on top)")  # fmt: skip
    return out


def slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def plot_gallery(folder: Path, name: str, grids: dict[str, tuple[OccupancyGrid, np.ndarray, Row]]) -> str:
    """One PNG for the log: the reference map, then ours under each condition; returns the file name."""
    panels = []
    for key in ("ref", "a", "b", "c"):
        if key not in grids:
            continue
        grid, ends, src = grids[key]
        if src.method == REF:
            title = "reference: radish corrected poses"
        elif key == "ref":
            title = f"reference: yag-slam's map ({src.condition})"
        else:
            title = f"ours ({key})"
        if src.ate_ref:
            title += f", ATE {src.ate_ref['rmse_m']:.2f} m"
        elif src.ate_ours_a:
            title += f", ATE {src.ate_ours_a['rmse_m']:.2f} m vs ours (a)"
        if src.map:
            title += f", walls {100 * src.map['wall_thickness_m']:.1f} cm"
            kept = src.map["hits_kept_share"]
            title += f", kept {100 * kept:.0f} %" if math.isfinite(kept) else ""
        panels.append(MapPanel(title, grid, ends))
    file = f"{slug(name)}.png"
    plot_map_gallery(folder / file, panels, title=name, width_px=800, columns=2)
    return file


def markdown(rows: list[Row], *, command: str, seed: int, galleries: dict[str, str], image_prefix: str,
             command_timing: dict[str, Any] | None = None) -> str:
    out = [
        "Every 2D log of `../shared/data/lidar2d/` through `lidarslam.slam2d.Slam2D` with its default config (the "
        "same for every log and condition), under three odometry conditions (issue 12): (a) odometry as logged; "
        f"(b) the logged increments degraded by `lidarslam.sim.odometry.degrade_odometry` (seed {seed}: +3 % "
        "translation scale, 1.5°/m heading drift, 2 cm and 0.5° white noise per step); (c) no odometry (dense: "
        "logs that must track without it; sparse: reported). A log without odometry gets (c) only. Peers run in "
        f"the same process on the same scans: {YAG} under every condition (with no odometry every scan enters its "
        f"graph), {KISS} once per log (it never reads odometry), shown under (c); `{ODOM}` is the odometry the "
        "methods were given, `reference poses` the radish corrected poses' own map.",
        "",
        *table(rows, seed),
        "",
        "ATE: after SE(2) alignment, paired by scan index, against the radish logs' SLAM-corrected FLASER poses "
        "(whose odometry fields hold the same poses: in (a) the input there is the reference itself); on logs "
        "without reference poses against our own condition-(a) trajectory (a consistency check, not accuracy). "
        "mit-csail relations: the Kümmerle et al. (2009) metric over `mit-csail.relations` (mean translational and "
        "rotational error). Wall and CPU seconds: the pipeline alone, reading excluded; RTF: the log's duration "
        "over wall time, where its stamps increase (radish csail, intel, orebro and sick-laserazos have none). "
        "Map columns: `lidarslam.eval.map_consistency` on a grid (0.05 m) of every n-th scan drawn at each "
        "method's poses (the same scans for every method of a log, n so that ~150k beams are drawn): walls, the "
        "median (90th percentile) RMS spread of the hit cells about lines fitted within 0.3 m, which a doubled or "
        "smeared wall raises; hits kept, the share of the cells hit by beams that the grid still holds occupied, "
        "which falls where a misplaced scan's rays cross walls; occupied, the occupied share of the observed "
        "cells, which a surviving ghost wall raises and a torn map lowers; area, the observed floor, which a "
        "map drawn twice inflates. None is an accuracy: read them against the same log's map at the reference "
        "poses (row `ref`) or against the other methods. A map broken into rigid pieces keeps straight walls and "
        "shows in the other three.",
        "",
        f"Command: `{command}`",
        "",
        "### Goals of issue 12",
        "",
        *goals(rows, command_timing),
        "",
    ]
    if any(r.extra.get("closure_check") or r.extra.get("relations_audit") for r in rows):
        out += ["### mit-csail: the closures and the relations", ""]
    for r in rows:
        check = r.extra.get("closure_check")
        if check:
            closures = check["closures"]
            spanning = [c for c in closures if c["kind"] == "spanning"]
            worst_rot = max((c["max_rot_deg"] or 0.0) for c in closures) if closures else 0.0
            worst_chi2 = max(c["chi2_final"] for c in closures) if closures else 0.0
            out += [
                f"Closure check ({r.log}, {r.condition}): each of the {len(closures)} accepted closures against the "
                f"relations around its two scans ({len(spanning)} have relations spanning it, ends within 10 scans of "
                f"both): worst {check['worst_trans_m']} m / {worst_rot}° (a false closure shows as decimetres); chi² "
                f"of every closure against the refined graph at most {worst_chi2} (gate 16).",
                "",
            ]
        audit = r.extra.get("relations_audit")
        if audit:
            out += [_audit_text(r.log, audit), ""]
    if galleries:
        out += [
            "### Map gallery",
            "",
            "Each log's maps in one frame (each trajectory laid onto the reference by SE(2) alignment): the map at the "
            "reference poses (radish corrected poses; elsewhere yag-slam's map, itself no ground truth), then ours "
            "under each condition run. Black occupied, white free, grey unobserved.",
            "",
        ]
        out += [f"![{name}]({image_prefix}{file})" for name, file in galleries.items()]
        out.append("")
    return "\n".join(out)


def _audit_text(log: str, audit: dict[str, Any]) -> str:
    sh, lo, lat, tri = audit["short"], audit["long"], audit["lattice_floor"], audit["triangles"]
    return (
        f"Relations audit ({log}, a): relations spanning ≤ {sh['span']} scans ({sh['n']}) "
        f"{sh['trans_m']:.4f} m / {sh['rot_deg']:.3f}°, longer ones ({lo['n']}) {lo['trans_m']:.4f} m / "
        f"{lo['rot_deg']:.3f}°. The reference itself: of the {sh['n']} short relations, {audit['on_lattice']} "
        f"differ from the log's odometry translation by a vector of a 5 cm grid ({audit['odometry_equal']} by "
        f"zero) and {audit['heading_lattice']} from its heading by steps of 0.25° (one common offset); our "
        f"short relative poses against the nearest point of that lattice around the odometry: "
        f"{lat['trans_m']:.4f} m / {lat['rot_deg']:.3f}° (the resolution floor of such a reference); "
        f"our heading falls in the reference's own 0.25° step for {audit['heading_steps_off'][0]} of them, "
        f"one step off for {audit['heading_steps_off'][1]}, two or more for {audit['heading_steps_off'][2]}; "
        f"the {tri['n']} relation triangles close to {tri['trans_m']:.4f} m / {tri['rot_deg']:.3f}°."
    )
