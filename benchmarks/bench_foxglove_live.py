"""Latency of the live Foxglove stream: from a frame's upload to the Foxglove WebSocket update that includes it.

    .venv/bin/python benchmarks/bench_foxglove_live.py            # writes benchmarks/results/foxglove_live.json
    .venv/bin/python benchmarks/bench_foxglove_live.py --quick    # fewer frames, prints only

``lidarslam serve --foxglove-port N`` runs as a subprocess (SQLite, its worker process); this process uploads one
10 Hz session over HTTP and is a Foxglove protocol client (``lidarslam.service.foxglove_ws_client``) subscribed to
the session's topics. Every message carries its frame's stamp as log time, so each arrival pairs with the upload of
that frame (the request sent, same clock). Reported per capture, ms:

- ``pose``: upload -> the frame's ``/sessions/SID/tf`` arrives (every frame);
- ``map``: upload of the newest frame a ``/sessions/SID/map`` update includes -> its arrival (one update per map
  change: a 2D keyframe, a 3D keyframe, a loop closure); the goal is p95 <= 200 ms;
- ``map_per_frame``: per frame, the time until a map update including it arrived (a frame that is no keyframe
  shows with the next keyframe: this is mostly the keyframe spacing);
- ``pose_delivery`` / ``map_delivery``: what the stream itself adds, from the worker's commit of the frame (the
  poses table) to the message's arrival; the rest of the latency is the worker's pace, which on a machine shared
  with other jobs (the 1-minute load average is recorded) falls behind 10 Hz for 3D frames.

Captures: the real Hokuyo log ../shared/data/lidar2d/hokuyo-urg-mines (10 Hz) or, when absent, the simulated RPLIDAR
office; with ``--depth`` also stray-office-a at 10 Hz (every 6th frame), where the 3D mapper's own time per frame
bounds what any stream can do.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench_service import STRAY, Server, depth_session, free_port, mines_bodies, stray_10hz, warm_up
from lidarslam.service.foxglove_ws_client import FoxgloveWsClient

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "foxglove_live.json"


class FoxgloveServer(Server):
    """``lidarslam serve --foxglove-port`` on free ports, until close()."""

    def __init__(self, db_url: str) -> None:
        self.ws_port = free_port()
        super().__init__(db_url, "--foxglove-port", str(self.ws_port))


def stats(values_ms: list[float]) -> dict[str, float]:
    v = np.asarray(values_ms, dtype=np.float64)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "p50": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())}


def stamps_of(bodies: list[bytes], ctype: str) -> list[float]:
    from lidarslam.service.depth_codec import parse_depth_binary
    from lidarslam.service.scan_codec import parse_scan_binary

    if "depth" in ctype:
        return [float(parse_depth_binary(b, max_seq=1 << 40, max_pixels=1 << 24).stamp) for b in bodies]
    return [float(parse_scan_binary(b, max_seq=1 << 40, max_beams=1 << 16).stamp) for b in bodies]


def live_latency(server: FoxgloveServer, db_url: str, kind: str, params: dict[str, Any], bodies: list[bytes],
                 ctype: str, rate_hz: float) -> dict[str, Any]:
    """One session at ``rate_hz`` with a Foxglove client on its topics: the latencies of the module docstring."""
    stamps = stamps_of(bodies, ctype)
    index = {max(0, round(s * 1e9)): i for i, s in enumerate(stamps)}
    with httpx.Client(base_url=server.url, timeout=30) as c:
        with FoxgloveWsClient(f"ws://127.0.0.1:{server.ws_port}") as ws:  # connected before the session exists
            body = c.post("/api/v1/sessions", json={"kind": kind, "name": "foxglove bench", **params}).json()
            sid, h = body["id"], {"Authorization": f"Bearer {body['token']}", "Content-Type": ctype}
            prefix = f"/sessions/{sid}/"
            ws.wait_advertised(prefix + "map")
            sent: list[float] = []
            t0 = time.monotonic()
            for i, b in enumerate(bodies):
                delay = t0 + i / rate_hz - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                sent.append(time.monotonic())
                if c.post(f"/api/v1/sessions/{sid}/frames", content=b, headers=h).status_code != 200:
                    raise RuntimeError(f"frame {i} refused")
            deadline = time.monotonic() + 900  # every frame processed (a failed one has no pose, so no tf)
            while c.get(f"/api/v1/sessions/{sid}", headers=h).json()["frames_processed"] < len(bodies):
                if time.monotonic() > deadline:
                    raise RuntimeError("the worker did not process every frame within 900 s")
                time.sleep(0.1)
            time.sleep(0.5)  # the last messages on their way
            tfs, maps = ws.received(prefix + "tf"), ws.received(prefix + "map")
            statuses = ws.statuses
        committed = commit_times(db_url, sid)
        c.delete(f"/api/v1/sessions/{sid}", headers=h)
    pose = [1000 * (m.arrived_s - sent[index[m.log_time_ns]]) for m in tfs if m.log_time_ns in index]
    newest = [(m.arrived_s, index[m.log_time_ns]) for m in maps if m.log_time_ns in index]
    map_ms = [1000 * (t - sent[i]) for t, i in newest]
    per_frame, k = [], 0
    for i in range(len(bodies)):
        while k < len(newest) and newest[k][1] < i:
            k += 1
        if k < len(newest):
            per_frame.append(1000 * (newest[k][0] - sent[i]))
    # what the stream adds: the worker's commit of the frame (wall clock) -> the message's arrival
    wall = time.time() - time.monotonic()
    delivery = [1000 * (m.arrived_s + wall - committed[index[m.log_time_ns]]) for m in tfs
                if index.get(m.log_time_ns) in committed]
    map_delivery = [1000 * (t + wall - committed[i]) for t, i in newest if i in committed]
    return {"kind": kind, "frames": len(bodies), "rate_hz": rate_hz, "poses": len(tfs), "map_updates": len(maps),
            "pose_ms": stats(pose), "map_ms": stats(map_ms), "map_per_frame_ms": stats(per_frame),
            "pose_delivery_ms": stats(delivery), "map_delivery_ms": stats(map_delivery),
            "load_average_1min": os.getloadavg()[0], "server_statuses": statuses[:10]}


def commit_times(db_url: str, sid: str) -> dict[int, float]:
    """seq -> when the worker committed the frame's pose (the poses table, wall clock)."""
    from sqlalchemy import create_engine, text

    engine = create_engine(db_url)
    with engine.connect() as conn:
        rows = conn.execute(text("SELECT seq, processed_at FROM poses WHERE session_id = :s"), {"s": sid}).all()
    engine.dispose()
    return {int(r[0]): float(r[1]) for r in rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--quick", action="store_true", help="100 frames, print only")
    ap.add_argument("--depth", action="store_true", help="also stray-office-a at 10 Hz")
    args = ap.parse_args(argv)
    n = 100 if args.quick else args.frames
    results: dict[str, Any] = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, shared with other jobs",
                               "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()), "captures": {}}
    with tempfile.TemporaryDirectory() as tmp:
        db_url = f"sqlite:///{tmp}/bench.db"
        server = FoxgloveServer(db_url)
        try:
            results["warm_up_ms"] = warm_up(server.url, db_url)
            bodies, params, source = mines_bodies(n)
            results["captures"][source] = live_latency(server, db_url, "lidar2d", params, bodies,
                                                       "application/octet-stream", 10.0)
            if args.depth and STRAY.exists():
                dbodies, dparams = depth_session(stray_10hz(n))
                results["captures"]["stray-office-a (iPhone LiDAR, every 6th frame: 10 Hz)"] = live_latency(
                    server, db_url, "depth", dparams, dbodies, "application/x-lidarslam-depth", 10.0)
        finally:
            server.close()
    print(json.dumps(results, indent=2))
    if not args.quick:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
