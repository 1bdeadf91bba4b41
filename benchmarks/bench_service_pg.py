"""Two sessions on PostgreSQL, mapped by one worker and then by two: are they processed in parallel?

    .venv/bin/python benchmarks/bench_service_pg.py [--frames N] [--json]

A throw-away PostgreSQL cluster on a loopback port; two lidar2d sessions of N simulated RPLIDAR A2 scans each are
stored first, then k = 1 or 2 worker processes (single-threaded BLAS, as `lidarslam serve` runs them) are started
and the wall time from the first processed frame to the last is taken from the sessions' status. With two
workers the sessions should be mapped at the same time (their processing intervals overlap) and the whole in
about half the time on this 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests" / "reliability"))
sys.path.insert(0, str(HERE))

import reliability_helpers as rh  # noqa: E402

import bench_service  # noqa: E402


def _sessions(client: Any, n: int, frames: int) -> list[tuple[str, dict[str, str]]]:
    """``n`` lidar2d sessions holding the same ``frames`` simulated scans (binary uploads, as bench_service's)."""
    bodies, params = bench_service.scan_bodies(frames)
    out = []
    for _ in range(n):
        created = client.post("/api/v1/sessions", json={"kind": "lidar2d", **params}).json()
        auth = {"Authorization": f"Bearer {created['token']}"}
        for body in bodies:
            res = client.post(f"/api/v1/sessions/{created['id']}/frames", content=body,
                              headers={**auth, "Content-Type": "application/octet-stream"})  # fmt: skip
            if res.status_code != 200:
                raise RuntimeError(res.text)
        out.append((created["id"], auth))
    return out


def run(url: str, workers: int, frames: int) -> dict[str, Any]:
    from fastapi.testclient import TestClient

    from lidarslam.service.app import create_app
    from lidarslam.service.settings import Settings

    client = TestClient(create_app(Settings(db_url=url)))
    sessions = _sessions(client, 2, frames)
    env = {**os.environ, **rh.SINGLE_THREADED}
    cmd = [sys.executable, "-m", "lidarslam.cli.main", "worker", "--db", url]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for _ in range(workers)]  # fmt: skip
    first: dict[str, float] = {}
    done: dict[str, float] = {}
    try:
        deadline = time.monotonic() + 600
        while len(done) < len(sessions) and time.monotonic() < deadline:
            for sid, auth in sessions:
                n = client.get(f"/api/v1/sessions/{sid}", headers=auth).json()["frames_processed"]
                now = time.monotonic()
                if n > 0:
                    first.setdefault(sid, now)
                if n >= frames:
                    done.setdefault(sid, now)
            time.sleep(0.02)
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=10)
    if len(done) < len(sessions):
        raise RuntimeError(f"{workers} worker(s): the sessions were not mapped within 600 s")
    spans = [(first[sid], done[sid]) for sid, _ in sessions]
    overlap = max(0.0, min(e for _, e in spans) - max(s for s, _ in spans))
    wall = max(e for _, e in spans) - min(s for s, _ in spans)
    return {"workers": workers, "sessions": len(sessions), "frames_each": frames, "wall_s": wall,
            "overlap_s": overlap, "frames_per_s": len(sessions) * frames / wall}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=400, help="scans per session")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with rh.pg_cluster() as pg:
        if pg is None:
            raise SystemExit("PostgreSQL is not installed (apt-get install postgresql)")
        rows = [run(pg.url, k, args.frames) for k in (1, 2)]
    if args.json:
        for r in rows:
            print(json.dumps(r))
        return
    print(f"load average {os.getloadavg()[0]:.1f}; two lidar2d sessions of {args.frames} scans on PostgreSQL")
    print("| workers | wall s | frames/s | sessions processed at the same time (s) |")
    print("|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['workers']} | {r['wall_s']:.2f} | {r['frames_per_s']:.0f} | {r['overlap_s']:.2f} |")
    print(f"speed-up with two workers: {rows[0]['wall_s'] / rows[1]['wall_s']:.2f}x")


if __name__ == "__main__":
    main()
