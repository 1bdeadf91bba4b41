"""The long reliability runs (``make soak``): fuzzing with many examples, many seeded kill -9 cycles of the
worker and the server, PostgreSQL restarted under load, concurrent uploads from many simulated clients on
loopback, and issue 14's attacks each beside a 10 Hz client (benchmarks/soak_attacks.py).

    .venv/bin/python benchmarks/soak.py                    # moderate (~10-15 min on 2 cores)
    .venv/bin/python benchmarks/soak.py --scale 0.3        # a quick look
    .venv/bin/python benchmarks/soak.py --scale 4          # an overnight-style run
    .venv/bin/python benchmarks/soak.py --phases attacks   # some phases only: fuzz,api,uploads,crashes,...

At normal priority: the attacks phase measures a bystander's latency beside the server, and lowers only its own
attackers (a process of their own at nice 19, as on another machine; benchmarks/soak_attacks.py).

Every phase writes only its own block of ``docs/RELIABILITY.md``, between ``<!-- soak:PHASE -->`` and
``<!-- /soak:PHASE -->`` (:func:`replace_block`); what is outside the blocks is written by hand and kept. A phase
not run leaves its block as it was. Every phase is bounded in count and time and stops by itself. The quick
versions of the same attacks run in ``make test`` (tests/reliability/).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests" / "reliability"
sys.path.insert(0, str(TESTS))

import httpx  # noqa: E402
import reliability_helpers as rh  # noqa: E402

PHASES = ("fuzz", "api", "uploads", "crashes", "load", "attacks")


def log(msg: str) -> None:
    print(f"[soak {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ---------------------------------------------------------------- pytest-driven phases


def run_pytest(test_file: str, env: dict[str, str], stats_var: str, workdir: Path) -> tuple[dict[str, Any], str]:
    """Run one reliability test file with more examples; returns (the counts it wrote, pytest's summary line)."""
    out = workdir / f"{Path(test_file).stem}.json"
    cmd = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", str(TESTS / test_file)]
    res = subprocess.run(cmd, env={**os.environ, **env, stats_var: str(out)}, capture_output=True, text=True,
                         cwd=ROOT, timeout=3600)  # fmt: skip
    out_lines = res.stdout.strip().splitlines() or ["(no output)"]
    summary = next((x for x in reversed(out_lines) if " passed" in x or " failed" in x), out_lines[-1]).strip("= ")
    if res.returncode != 0:
        log(f"{test_file} FAILED:\n{res.stdout[-4000:]}")
    counts = json.loads(out.read_text()) if out.exists() else {}
    return counts, ("FAILED: " if res.returncode else "") + summary


# ---------------------------------------------------------------- crash cycles


def worker_kill_cycles(workdir: Path, sessions: int, kills_each: int, frames: int) -> dict[str, Any]:
    """``sessions`` sessions, each processed with ``kills_each`` seeded SIGKILLs of the worker; every result is
    compared frame by frame with an uninterrupted run of the same capture."""
    sensor, scans = rh.sim_scans(frames, seed=11)
    ref_url = f"sqlite:///{workdir / 'ref.db'}"
    ref_sid = rh.store_session(ref_url, scans, sensor)
    rh.run_worker_to_end(ref_url, ref_sid, frames, workdir)
    ref = rh.processed_poses(ref_url, ref_sid)
    out = {"sessions": sessions, "kills": 0, "landed": 0, "lost": 0, "duplicated": 0, "mismatched": 0, "frames": 0}
    for k in range(sessions):
        url = f"sqlite:///{workdir / f'crash{k}.db'}"
        sid = rh.store_session(url, scans, sensor)
        try:
            out["landed"] += rh.crash_cycles(url, sid, frames, workdir, kills=kills_each, seed=1000 + k)
            got = rh.processed_poses(url, sid)
        except AssertionError:  # processed_poses refuses a frame processed twice
            out["duplicated"] += 1
            continue
        out["kills"] += kills_each
        out["frames"] += frames
        out["lost"] += len(set(range(frames)) - set(got))
        out["mismatched"] += sum(1 for s in range(frames) if s in got and got[s][0] != ref[s][0])
        log(f"worker kill cycles: session {k + 1}/{sessions} done ({out['landed']} kills landed mid-session)")
    return out


@dataclass
class Uploader:
    """One simulated client: uploads its capture in order, re-sending a frame until it is acknowledged."""

    url: str
    sid: str
    token: str
    bodies: list[bytes]
    rate_hz: float = 0.0
    stop_at: float = float("inf")
    acked: dict[int, float] = field(default_factory=dict)
    latencies_ms: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    retries: int = 0

    def run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=10) as http:
            start = time.monotonic()
            for i, body in enumerate(self.bodies):
                if time.monotonic() > self.stop_at:
                    return
                if self.rate_hz > 0:
                    time.sleep(max(0.0, start + i / self.rate_hz - time.monotonic()))
                for _attempt in range(2000):
                    t0 = time.perf_counter()
                    try:
                        res = http.post(f"/api/v1/sessions/{self.sid}/frames", content=body,
                                        headers=rh.binary_headers(self.token))  # fmt: skip
                    except httpx.HTTPError:
                        self.retries += 1
                        time.sleep(0.05)
                        continue
                    if res.status_code == 200:
                        self.latencies_ms.append(1000 * (time.perf_counter() - t0))
                        self.acked[i] = time.monotonic()
                        break
                    if res.status_code in (503, 429):
                        self.retries += 1
                        time.sleep(float(res.headers.get("retry-after", "0.2")) * 0.1)
                        continue
                    self.errors.append(f"frame {i}: {res.status_code} {res.text[:200]}")
                    break


def new_session(url: str, sensor: Any) -> tuple[str, str]:
    for _ in range(200):
        try:
            res = httpx.post(f"{url}/api/v1/sessions", json=rh.lidar_session_body(sensor), timeout=10)
            if res.status_code == 201:
                body = res.json()
                return body["id"], body["token"]
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError("cannot create a session")


def stored_seqs(db_url: str, sid: str) -> list[int]:
    from sqlalchemy import select

    from lidarslam.service.db import Database
    from lidarslam.service.models import FrameRow

    db = Database(db_url)
    try:
        with db.read() as s:
            return [int(v) for v in s.scalars(select(FrameRow.seq).where(FrameRow.session_id == sid))]
    finally:
        db.dispose()


def server_kill_cycles(workdir: Path, cycles: int, frames: int) -> dict[str, Any]:
    """A client uploads while the server is SIGKILLed ``cycles`` times at seeded moments and restarted."""
    import random

    sensor, scans = rh.sim_scans(frames, seed=5)
    db_url = f"sqlite:///{workdir / 'server-kill.db'}"
    server = rh.start_server(db_url, workdir)
    sid, token = new_session(server.url, sensor)
    client = Uploader(server.url, sid, token, [rh.scan_binary(i, s) for i, s in enumerate(scans)], rate_hz=40)
    thread = threading.Thread(target=client.run)
    thread.start()
    rng = random.Random(99)
    kills: list[float] = []
    try:
        for c in range(cycles):
            target = (c + 1) * frames // (cycles + 1) + rng.randrange(-3, 4)
            while len(client.acked) < target and thread.is_alive():
                time.sleep(0.005)
            time.sleep(rng.uniform(0, 0.02))
            kills.append(time.monotonic())
            server.stop(signal.SIGKILL)
            server = rh.start_server(db_url, workdir, port=server.port)
        thread.join(timeout=600)
    finally:
        server.stop()
    stored = stored_seqs(db_url, sid)
    acked_before = {s for s, t in client.acked.items() if kills and t < kills[-1]}
    return {
        "kills": len(kills),
        "acked": len(client.acked),
        "lost": len(set(client.acked) - set(stored)) + len(acked_before - set(stored)),
        "duplicated": len(stored) - len(set(stored)),
        "errors": len(client.errors),
        "retries": client.retries,
    }


def postgres_restart_under_load(workdir: Path, clients: int, frames: int, restarts: int) -> dict[str, Any]:
    """Clients upload to a server on PostgreSQL with a worker beside it while PostgreSQL is stopped and
    started ``restarts`` times; every session must end processed exactly once, equal to an uninterrupted run."""
    sensor, scans = rh.sim_scans(frames, seed=3)
    ref_url = f"sqlite:///{workdir / 'pg-ref.db'}"
    ref_sid = rh.store_session(ref_url, scans, sensor)
    rh.run_worker_to_end(ref_url, ref_sid, frames, workdir)
    ref = rh.processed_poses(ref_url, ref_sid)
    with rh.pg_cluster() as pg:
        if pg is None:
            return {"skipped": "PostgreSQL is not installed"}
        db_url = pg.fresh_database("soak")
        server = rh.start_server(db_url, workdir)
        worker = rh.spawn_worker(db_url, workdir, lease_s=2.0)
        bodies = [rh.scan_binary(i, s) for i, s in enumerate(scans)]
        ups = [Uploader(server.url, *new_session(server.url, sensor), bodies, rate_hz=10) for _ in range(clients)]
        threads = [threading.Thread(target=u.run) for u in ups]
        for t in threads:
            t.start()
        downtime = []
        try:
            for _ in range(restarts):
                time.sleep(frames / 10 / (restarts + 1))
                t0 = time.monotonic()
                pg.stop("fast")
                time.sleep(1.5)
                pg.start()
                downtime.append(time.monotonic() - t0)
            for t in threads:
                t.join(timeout=600)
            deadline = time.monotonic() + 240
            while time.monotonic() < deadline:
                if all(len(rh.processed_poses(db_url, u.sid)) == frames for u in ups):
                    break
                time.sleep(0.5)
            results = [rh.processed_poses(db_url, u.sid) for u in ups]
            stored = [stored_seqs(db_url, u.sid) for u in ups]
        finally:
            worker.kill()
            worker.wait()
            server.stop()
    return {
        "clients": clients,
        "restarts": restarts,
        "downtime_s": round(sum(downtime), 1),
        "acked": sum(len(u.acked) for u in ups),
        "lost": sum(len(set(u.acked) - set(s)) for u, s in zip(ups, stored, strict=True)),
        "duplicated": sum(len(s) - len(set(s)) for s in stored),
        "processed": sum(len(r) for r in results),
        "mismatched": sum(1 for r in results for q in range(frames) if q not in r or r[q][0] != ref[q][0]),
        "errors": sum(len(u.errors) for u in ups),
        "retries": sum(u.retries for u in ups),
    }


# ---------------------------------------------------------------- load


def load_phase(workdir: Path, clients: int, seconds: float, rate_hz: float, frames: int) -> dict[str, Any]:
    """``clients`` simulated lidars, each with its own session, upload for ``seconds`` (``rate_hz`` 0: as fast
    as accepted) to a server with a worker process; server RSS is sampled every second."""
    sensor, scans = rh.sim_scans(frames, seed=1)
    bodies = [rh.scan_binary(i, s) for i, s in enumerate(scans)]
    db_url = f"sqlite:///{workdir / f'load-{clients}-{rate_hz}.db'}"
    server = rh.start_server(db_url, workdir, worker=True)
    memory: list[float] = []
    try:
        stop_at = time.monotonic() + seconds
        ups = [Uploader(server.url, *new_session(server.url, sensor), bodies, rate_hz=rate_hz, stop_at=stop_at)
               for _ in range(clients)]  # fmt: skip
        threads = [threading.Thread(target=u.run) for u in ups]
        t0 = time.monotonic()
        for u in ups:  # the clock starts once every session exists
            u.stop_at = t0 + seconds
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads):
            memory.append(sum(rh.rss_mb(p.pid) for p in [server.proc] if p.poll() is None))
            time.sleep(1.0)
        elapsed = time.monotonic() - t0
        stored = {u.sid: stored_seqs(db_url, u.sid) for u in ups}
        with httpx.Client(base_url=server.url, timeout=10) as http:
            processed = sum(
                http.get(f"/api/v1/sessions/{u.sid}", headers=rh.auth(u.token)).json()["frames_processed"] for u in ups
            )
    finally:
        server.stop()
    lat = sorted(x for u in ups for x in u.latencies_ms)
    acked = sum(len(u.acked) for u in ups)

    def pct(p: float) -> float:
        return round(lat[min(len(lat) - 1, int(p * len(lat)))], 1) if lat else float("nan")

    return {
        "clients": clients,
        "rate_hz": rate_hz,
        "seconds": round(elapsed, 1),
        "acked": acked,
        "frames_per_s": round(acked / elapsed, 1),
        "p50_ms": pct(0.50),
        "p95_ms": pct(0.95),
        "p99_ms": pct(0.99),
        "mean_ms": round(statistics.fmean(lat), 1) if lat else float("nan"),
        "errors": sum(len(u.errors) for u in ups),
        "retries": sum(u.retries for u in ups),
        "lost": sum(len(set(u.acked) - set(stored[u.sid])) for u in ups),
        "processed": processed,
        "rss_mb_start": round(memory[0]) if memory else 0,
        "rss_mb_max": round(max(memory)) if memory else 0,
        "rss_mb_end": round(memory[-1]) if memory else 0,
        "rss_mb_series": [round(m) for m in memory],
    }


# ---------------------------------------------------------------- report


def replace_block(doc: Path, name: str, lines: list[str]) -> None:
    """Write ``lines`` between ``<!-- soak:NAME -->`` and ``<!-- /soak:NAME -->`` of ``doc``, leaving the rest of the
    file as it is; a block not there yet is appended at the end."""
    text = doc.read_text(encoding="utf-8") if doc.exists() else "# Reliability and security\n"
    begin, end = f"<!-- soak:{name} -->", f"<!-- /soak:{name} -->"
    block = "\n".join([begin, *lines, end])
    i, j = text.find(begin), text.find(end)
    found = i >= 0 and j > i
    text = text[:i] + block + text[j + len(end) :] if found else text.rstrip() + "\n\n" + block + "\n"
    doc.write_text(text, encoding="utf-8")


def header_lines(results: dict[str, Any], command: str) -> list[str]:
    return [
        "Regenerate with",
        "",
        "    .venv/bin/python benchmarks/soak.py                   # every phase (`make soak`)",
        "    .venv/bin/python benchmarks/soak.py --phases attacks  # some: fuzz,api,uploads,crashes,load,attacks",
        "",
        "at normal priority (the attacks phase runs its attackers at nice 19 itself).",
        "",
        f"The latest run: `{command}`, {results['date']} on {results['machine']}, {results['duration_min']:.1f} min; "
        "each block names the run that wrote it. The quick versions of every attack run in `make test` "
        "(`tests/reliability/`).",
    ]


def fuzz_lines(results: dict[str, Any]) -> list[str]:
    lines = [
        "## Readers fuzzed (hypothesis)",
        "",
        "Valid seeds (written by the project's writers, plus the head of the real recordings in ../shared/data) are "
        "truncated, bit-flipped, cut, spliced and given hostile tokens (`nan`, `1e309`, `-1`, 20-digit counts, "
        "non-ASCII); random bytes and token soup too. *Clean* = parsed, or refused with a `LidarSlamError` that has "
        "a message; *escaped* = any other exception (IndexError, ValueError, struct.error, UnicodeDecodeError, "
        "MemoryError...) or an example over the 5 s deadline.",
        "",
        "| reader | inputs tried | parsed | refused cleanly | escaped |",
        "|---|---:|---:|---:|---:|",
    ]
    fuzz = results["fuzz"]["counts"]
    for reader in sorted(fuzz):
        r = fuzz[reader]
        lines.append(f"| {reader} | {r['tried']} | {r['parsed']} | {r['rejected']} | {r['escaped']} |")
    tot = {k: sum(r[k] for r in fuzz.values()) for k in ("tried", "parsed", "rejected", "escaped")}
    lines += [f"| **all** | **{tot['tried']}** | {tot['parsed']} | {tot['rejected']} | **{tot['escaped']}** |", "",
              f"pytest: {results['fuzz']['summary']}"]  # fmt: skip
    return lines


def api_lines(results: dict[str, Any]) -> list[str]:
    lines = [
        "## API fuzzed from its OpenAPI schema (schemathesis)",
        "",
        "Valid and invalid cases for every operation, half of them aimed at a real session (its id, and its own, "
        "a foreign or the admin token) so bodies reach validation. *Clean* = no 5xx, and every 4xx a JSON body "
        '`{"error", "status"}` (503s with `Retry-After`).',
        "",
        "| endpoint | SQLite tried / clean | PostgreSQL tried / clean |",
        "|---|---:|---:|",
    ]
    api = results["api"]["counts"]
    endpoints = sorted({k.split(" ", 1)[1] for k in api})
    for ep in endpoints:
        cells = []
        for dbn in ("sqlite", "postgresql"):
            r = api.get(f"{dbn} {ep}")
            cells.append(f"{r['tried']} / {r['clean']}" if r else "skipped")
        lines.append(f"| `{ep}` | {cells[0]} | {cells[1]} |")
    atot = {k: sum(r[k] for r in api.values()) for k in ("tried", "clean")}
    lines += [f"| **all** | **{atot['tried']} tried, {atot['clean']} clean** | |", "",
              f"pytest: {results['api']['summary']}"]  # fmt: skip
    return lines


def uploads_lines(results: dict[str, Any]) -> list[str]:
    lines = [
        "## Hostile uploads and access attacks",
        "",
        "Each refused with a 4xx JSON error, nothing stored, the other session unaffected; memory measured on a "
        "real server process (psutil RSS).",
        "",
        "| attacks | kinds | attempts (each asserted refused: a miss fails the run) | refused |",
        "|---|---:|---:|---:|",
    ]
    uploads = {k: v for k, v in results["uploads"]["counts"].items() if not k.startswith("_")}
    access = results["access"]["counts"]
    lines.append(f"| hostile uploads | {len(uploads)} | {sum(uploads.values())} | {sum(uploads.values())} |")
    for name, count in sorted(access.items()):
        lines.append(f"| access: {name} | 1 | {count} | {count} |")
    lines += ["", "The hostile uploads: " + "; ".join(f"{k} ({v})" for k, v in sorted(uploads.items())) + "."]
    growth = results["uploads"]["counts"].get("_server_rss_growth_mb", "?")
    concurrent = results["uploads"]["counts"].get("_server_rss_growth_concurrent_mb", "?")
    lines += [
        "",
        f"Server RSS growth while 10 000 x 10 000 PNGs, bomb PNGs and 64 MB bodies arrived one at a time: {growth} MB "
        f"(bound asserted: 120 MB); while 16 clients streamed 15 MB bodies at once: {concurrent} MB (bound: 160 MB).",
        "",
        f"pytest: uploads {results['uploads']['summary']}; access {results['access']['summary']}",
    ]
    return lines


def crashes_lines(results: dict[str, Any]) -> list[str]:
    wk, sk, pg = results["worker_kills"], results["server_kills"], results["postgres"]
    lines = [
        "## Crashes",
        "",
        "| scenario | cycles | frames | lost | processed twice | poses differing from an uninterrupted run |",
        "|---|---:|---:|---:|---:|---:|",
        f"| `kill -9` of the worker at seeded random points, restart ({wk['sessions']} sessions, "
        f"{wk['landed']} kills landed mid-session) | {wk['kills']} | {wk['frames']} | {wk['lost']} | "
        f"{wk['duplicated']} | {wk['mismatched']} |",
        f"| `kill -9` of the server during uploads, restart (client retries: {sk['retries']}) | {sk['kills']} | "
        f"{sk['acked']} acknowledged | {sk['lost']} | {sk['duplicated']} | n/a |",
    ]
    if "skipped" in pg:
        lines.append(f"| PostgreSQL restarted under load | skipped: {pg['skipped']} | | | | |")
    else:
        lines.append(
            f"| PostgreSQL stopped and restarted under load ({pg['clients']} clients, {pg['downtime_s']} s down, "
            f"{pg['retries']} client retries on 503) | {pg['restarts']} | {pg['acked']} acknowledged, "
            f"{pg['processed']} processed | {pg['lost']} | {pg['duplicated']} | {pg['mismatched']} |"
        )
    return lines


def load_lines(results: dict[str, Any]) -> list[str]:
    lines = [
        "## Load (loopback, SQLite, a worker process beside the server)",
        "",
        "| clients | pace | duration s | frames acknowledged | frames/s | p50 ms | p95 ms | p99 ms | errors "
        "| lost | processed | server RSS MB start / max / end |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for ld in results["load"]:
        pace = f"{ld['rate_hz']:g} Hz each" if ld["rate_hz"] > 0 else "as fast as accepted"
        lines.append(
            f"| {ld['clients']} | {pace} | {ld['seconds']} | {ld['acked']} | {ld['frames_per_s']} | {ld['p50_ms']} | "
            f"{ld['p95_ms']} | {ld['p99_ms']} | {ld['errors']} | {ld['lost']} | {ld['processed']} | "
            f"{ld['rss_mb_start']} / {ld['rss_mb_max']} / {ld['rss_mb_end']} |"
        )
    lines += [
        "",
        "Frames are 2D scans (RPLIDAR A2, LS2D binary body). *processed* counts frames the single worker had "
        "mapped when the uploads stopped (it catches up afterwards; mapping is slower than accepting).",
    ]
    return lines


def attacks_lines(results: dict[str, Any]) -> list[str]:
    from soak_attacks import report

    return ["## Issue 14's attacks, each beside a 10 Hz client", "", *report(results["attacks"]),
            "", f"pytest (the same attacks asserted, tests/reliability/): {results['attacks']['summary']}"]  # fmt: skip


def write_report(results: dict[str, Any], path: Path, command: str) -> None:
    """The blocks of the phases that ran (and the header naming this run); the rest of ``path`` is kept."""
    replace_block(path, "header", header_lines(results, command))
    stamp = ["", f"(phase `{{}}` of the soak run of {results['date']}, {results['machine']})"]
    renders = {"fuzz": fuzz_lines, "api": api_lines, "uploads": uploads_lines, "crashes": crashes_lines,
               "load": load_lines, "attacks": attacks_lines}  # fmt: skip
    for name in results["phases"]:
        replace_block(path, name, [*renders[name](results), stamp[0], stamp[1].format(name)])


# The quick, asserted versions of issue 14's attacks (tests/reliability/), run by the attacks phase.
ISSUE14_TESTS = ["test_stalled_bodies.py", "test_png_ihdr.py", "test_config_bounds.py", "test_frame_budget.py",
                 "test_json_bodies.py", "test_event_streams.py", "test_session_quota.py", "test_huge_integers.py",
                 "test_corrupt_database.py", "test_secrets.py", "test_small_items.py",
                 "test_frame_headers.py"]  # fmt: skip


def run_tests(files: list[str]) -> str:
    """pytest's summary line over ``files`` of tests/reliability/."""
    cmd = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *(str(TESTS / f) for f in files)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=3600)
    out_lines = res.stdout.strip().splitlines() or ["(no output)"]
    summary = next((x for x in reversed(out_lines) if " passed" in x or " failed" in x), out_lines[-1]).strip("= ")
    if res.returncode != 0:
        log(f"issue 14 tests FAILED:\n{res.stdout[-4000:]}")
    return ("FAILED: " if res.returncode else "") + summary


def run_phases(phases: list[str], s: float, work: Path, results: dict[str, Any]) -> None:
    if "fuzz" in phases:
        log("fuzzing the readers")
        counts, summary = run_pytest("test_fuzz_readers.py", {"LIDARSLAM_FUZZ_EXAMPLES": str(int(400 * s))},
                                     "LIDARSLAM_FUZZ_STATS", work)  # fmt: skip
        results["fuzz"] = {"counts": counts, "summary": summary}
        log(f"  {summary}")
    if "api" in phases:
        log("fuzzing the API (schemathesis)")
        counts, summary = run_pytest("test_api_schemathesis.py", {"LIDARSLAM_API_EXAMPLES": str(int(60 * s))},
                                     "LIDARSLAM_API_STATS", work)  # fmt: skip
        results["api"] = {"counts": counts, "summary": summary}
        log(f"  {summary}")
    if "uploads" in phases:
        log("hostile uploads and access attacks")
        counts, summary = run_pytest("test_hostile_uploads.py", {}, "LIDARSLAM_UPLOAD_STATS", work)
        results["uploads"] = {"counts": counts, "summary": summary}
        counts, summary = run_pytest("test_access.py", {}, "LIDARSLAM_ACCESS_STATS", work)
        results["access"] = {"counts": counts, "summary": summary}
    if "crashes" in phases:
        log("worker kill -9 cycles")
        results["worker_kills"] = worker_kill_cycles(work, sessions=max(1, int(6 * s)), kills_each=5, frames=40)
        log(f"  {results['worker_kills']}")
        log("server kill -9 cycles")
        results["server_kills"] = server_kill_cycles(work, cycles=max(1, int(6 * s)), frames=int(160 * max(s, 0.5)))
        log(f"  {results['server_kills']}")
        log("PostgreSQL restarts under load")
        results["postgres"] = postgres_restart_under_load(work, clients=4, frames=int(120 * max(s, 0.5)), restarts=3)
        log(f"  {results['postgres']}")
    if "load" in phases:
        results["load"] = []
        for clients, rate, secs in ((10, 10.0, 60 * s), (20, 0.0, 30 * s)):
            log(f"load: {clients} clients at {rate or 'max'} Hz for {secs:.0f} s")
            results["load"].append(load_phase(work, clients, max(5.0, secs), rate, frames=600))
            log(f"  { {k: v for k, v in results['load'][-1].items() if k != 'rss_mb_series'} }")
    if "attacks" in phases:
        from soak_attacks import run_attacks

        log("issue 14's attacks, each beside a 10 Hz client")
        results["attacks"] = run_attacks(work)
        for name, row in results["attacks"]["attacks"].items():
            log(f"  {name}: {row['outcome']}; p95 {row['bystander_p95_ms']} ms, RSS {row['server_rss_mb']}")
        log("issue 14's tests")
        results["attacks"]["summary"] = run_tests(ISSUE14_TESTS)
        log(f"  {results['attacks']['summary']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, default=1.0, help="multiply every count and duration")
    ap.add_argument("--phases", default=",".join(PHASES), help=f"comma-separated, of {','.join(PHASES)}")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "RELIABILITY.md")
    args = ap.parse_args()
    phases = [p.strip() for p in args.phases.split(",") if p.strip()]
    if unknown := sorted(set(phases) - set(PHASES)):
        ap.error(f"unknown phases {unknown}; choose from {','.join(PHASES)}")
    s = args.scale
    t_start = time.monotonic()
    results: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "phases": phases,
    }
    with tempfile.TemporaryDirectory(prefix="lidarslam-soak-") as tmp:
        run_phases(phases, s, Path(tmp), results)
    results["duration_min"] = (time.monotonic() - t_start) / 60
    niceness = os.nice(0)
    command = f"{f'nice -n {niceness} ' if niceness else ''}.venv/bin/python benchmarks/soak.py" + (
        f" --scale {s:g}" if s != 1.0 else "")  # fmt: skip
    if set(phases) != set(PHASES):
        command += f" --phases {','.join(phases)}"
    write_report(results, args.out, command)
    json_path = args.out.with_suffix(".json")
    previous = json.loads(json_path.read_text()) if json_path.exists() else {}
    previous.pop("bugs", None), previous.pop("open", None)  # hand-written in the Markdown now
    json_path.write_text(json.dumps({**previous, **results}, indent=1, default=str))
    log(f"wrote {args.out} ({results['duration_min']:.1f} min)")


if __name__ == "__main__":
    main()
