"""Throughput and latency of the mapping service on this machine (SQLite, server + worker processes).

    .venv/bin/python benchmarks/bench_service.py            # rewrites '## Mapping service' in docs/BENCHMARKS.md
    .venv/bin/python benchmarks/bench_service.py --quick    # shorter, prints only

(1) ten simulated phones, each its own depth session, uploading 256x192 depth frames at 10 Hz (the seed's
    interval) for D seconds: accepted frames/s, upload latency p50/p95/p99, errors, frames lost;
(2) the same ten clients as fast as the server accepts: the saturation rate;
(3) one live 10 Hz session (2D RPLIDAR, simulated; and depth when the real capture is there): how long after
    its upload each frame's pose is committed (frames.received_at -> poses.processed_at), p50/p95/max.
Frames are the real iPhone capture ../shared/data/depth/stray-office-a when present, else a synthetic room.
"""

from __future__ import annotations

import argparse
import http.client
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "BENCHMARKS.md"
SECTION = "## Mapping service"
STRAY = ROOT.parent / "shared" / "data" / "depth" / "stray-office-a"
ADMIN = "bench-admin"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def depth_frames(n: int) -> tuple[list[Any], dict[str, Any], str]:
    """(frames as (depth_m, confidence), session params, source name)."""
    if STRAY.exists():
        from lidarslam.io.depth_registry import read_capture

        cap = read_capture(STRAY)
        frames = [cap.frames[i] for i in range(min(n, len(cap.frames)))]
        K = frames[0].K
        h, w = frames[0].shape
        params = {
            "width": w,
            "height": h,
            "intrinsics": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]},
        }
        return [(f.depth, f.confidence, f.stamp) for f in frames], params, "stray-office-a (iPhone LiDAR)"
    h, w = 192, 256
    yy, xx = np.mgrid[0:h, 0:w]
    frames = [((2.0 + 0.002 * xx + 0.001 * yy + 0.01 * i).astype(np.float32), None, i / 60) for i in range(n)]
    params = {"width": w, "height": h, "intrinsics": {"fx": 212.0, "fy": 212.0, "cx": 128.0, "cy": 96.0}}
    return frames, params, "synthetic 256x192"


def encode_depth(seq: int, depth: Any, conf: Any, stamp: float) -> bytes:
    from lidarslam.service.codec import DepthUpload

    mm = np.where(np.isfinite(depth) & (depth > 0), np.round(depth * 1000.0), 0).astype(np.uint16)
    return DepthUpload(seq, float(stamp), mm, 0.001, conf, None, None).encode()


class Server:
    def __init__(self, db_url: str, *extra: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        cmd = [
            sys.executable,
            "-m",
            "lidarslam.cli.main",
            "serve",
            "--port",
            str(self.port),
            "--db",
            db_url,
            "--admin-token",
            ADMIN,
        ]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        raise RuntimeError("server did not start")

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def run_clients(
    url: str, params: dict[str, Any], bodies: list[bytes], clients: int, seconds: float, rate_hz: float
) -> dict[str, Any]:
    """``clients`` threads, each a session, sending ``bodies`` (cycled, re-sequenced) at rate_hz (0 = flat out)."""
    from lidarslam.service.codec import DEPTH_HEADER

    latencies: list[float] = []
    errors: list[str] = []
    sent: dict[str, int] = {}
    lock = threading.Lock()
    sessions = []
    with httpx.Client(base_url=url, timeout=30) as c:
        for k in range(clients):
            body = c.post("/api/v1/sessions", json={"kind": "depth", "name": f"bench {k}", **params}).json()
            sessions.append((body["id"], body["token"]))
    start_all = time.monotonic() + 0.2

    def client(sid: str, token: str, offset: int) -> None:
        # http.client with keep-alive: the cheapest Python client, so the server, not the client, is measured.
        n = 0
        lat: list[float] = []
        host, port = url.removeprefix("http://").split(":")
        conn = http.client.HTTPConnection(host, int(port), timeout=30)
        headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/x-lidarslam-depth"}
        while True:
            due = start_all + (n / rate_hz if rate_hz > 0 else 0) + offset * 0.01
            now = time.monotonic()
            if now - start_all > seconds:
                break
            if due > now:
                time.sleep(due - now)
            raw = bytearray(bodies[n % len(bodies)])
            head = list(DEPTH_HEADER.unpack_from(raw))
            head[3] = n
            DEPTH_HEADER.pack_into(raw, 0, *head)
            t0 = time.perf_counter()
            try:
                conn.request("POST", f"/api/v1/sessions/{sid}/frames", body=bytes(raw), headers=headers)
                res = conn.getresponse()
                text = res.read()
                ok = res.status == 200
                if not ok:
                    with lock:
                        errors.append(f"{res.status} {text[:80]!r}")
            except (OSError, http.client.HTTPException) as err:
                ok = False
                conn.close()
                conn = http.client.HTTPConnection(host, int(port), timeout=30)
                with lock:
                    errors.append(type(err).__name__)
            lat.append((time.perf_counter() - t0) * 1000)
            if ok:
                n += 1
        conn.close()
        with lock:
            latencies.extend(lat)
            sent[sid] = n

    threads = [threading.Thread(target=client, args=(sid, tok, k)) for k, (sid, tok) in enumerate(sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.monotonic() - start_all
    lost = 0
    with httpx.Client(base_url=url, timeout=30, headers={"Authorization": f"Bearer {ADMIN}"}) as c:
        for sid, _ in sessions:
            lost += sent[sid] - c.get(f"/api/v1/sessions/{sid}").json()["frames_received"]
        for sid, _ in sessions:
            c.delete(f"/api/v1/sessions/{sid}")
    lat = np.array(latencies)
    return {
        "clients": clients,
        "rate_hz": rate_hz,
        "frames": int(sum(sent.values())),
        "fps": sum(sent.values()) / elapsed,
        "p50": float(np.percentile(lat, 50)),
        "p95": float(np.percentile(lat, 95)),
        "p99": float(np.percentile(lat, 99)),
        "errors": len(errors),
        "lost": lost,
    }


def pose_latency(
    url: str, db_url: str, kind: str, params: dict[str, Any], bodies: list[bytes], ctype: str, rate_hz: float
) -> dict[str, Any]:
    """One live session at rate_hz: received_at -> processed_at of every frame, from the database."""
    from sqlalchemy import create_engine, text

    with httpx.Client(base_url=url, timeout=30) as c:
        body = c.post("/api/v1/sessions", json={"kind": kind, "name": "live", **params}).json()
        sid, h = body["id"], {"Authorization": f"Bearer {body['token']}", "Content-Type": ctype}
        t0 = time.monotonic()
        for i, b in enumerate(bodies):
            delay = t0 + i / rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            assert c.post(f"/api/v1/sessions/{sid}/frames", content=b, headers=h).status_code == 200
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            st = c.get(f"/api/v1/sessions/{sid}", headers=h).json()
            if st["frames_processed"] == len(bodies):
                break
            time.sleep(0.2)
    engine = create_engine(db_url)
    with engine.connect() as conn:
        rows = conn.execute(
            text(
                "SELECT p.processed_at - f.received_at FROM poses p JOIN frames f ON f.session_id = p.session_id "
                "AND f.seq = p.seq WHERE p.session_id = :s"
            ),
            {"s": sid},
        ).all()
        errs = conn.execute(
            text("SELECT count(*) FROM poses WHERE session_id = :s AND error IS NOT NULL"), {"s": sid}
        ).scalar()
    engine.dispose()
    d = np.array([r[0] for r in rows]) * 1000
    return {
        "kind": kind,
        "frames": len(d),
        "p50": float(np.median(d)),
        "p95": float(np.percentile(d, 95)),
        "max": float(d.max()),
        "errors": int(errs or 0),
    }


def end_to_end(url: str, params: dict[str, Any], bodies: list[bytes]) -> dict[str, Any]:
    """A 2D capture sent as fast as accepted, then waited for: upload and end-to-end (all processed) frames/s."""
    with httpx.Client(base_url=url, timeout=30) as c:
        body = c.post("/api/v1/sessions", json={"kind": "lidar2d", "name": "flat2d", **params}).json()
        sid = body["id"]
        h = {"Authorization": f"Bearer {body['token']}", "Content-Type": "application/octet-stream"}
        t0 = time.monotonic()
        for b in bodies:
            assert c.post(f"/api/v1/sessions/{sid}/frames", content=b, headers=h).status_code == 200
        upload_s = time.monotonic() - t0
        while c.get(f"/api/v1/sessions/{sid}", headers=h).json()["frames_processed"] < len(bodies):
            time.sleep(0.05)
        total_s = time.monotonic() - t0
    return {"frames": len(bodies), "upload_fps": len(bodies) / upload_s, "e2e_fps": len(bodies) / total_s}


def scan_bodies(n: int) -> tuple[list[bytes], dict[str, Any]]:
    from lidarslam.service.codec import ScanUpload
    from lidarslam.sim import sensors, simulate_sequence, worlds

    sensor = sensors.RPLIDAR_A2
    scans = simulate_sequence(worlds.office(), sensor, worlds.office_path(n), np.random.default_rng(0))
    bodies = [
        ScanUpload(i, s.stamp, s.ranges.astype(np.float32), None, tuple(s.odom.as_vector())).encode()
        for i, s in enumerate(scans)
    ]
    return bodies, {
        "angles": np.asarray(sensor.angles).tolist(),
        "range_min": sensor.range_min,
        "range_max": sensor.range_max,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--only-accept", action="store_true", help="only the upload loads, server without worker")
    args = ap.parse_args(argv)
    if args.quick:
        args.seconds, args.no_write = 3.0, True
    load0 = os.getloadavg()[0]
    frames, params, source = depth_frames(60)
    bodies = [encode_depth(i, d, c, s) for i, (d, c, s) in enumerate(frames)]
    tmp = Path(tempfile.mkdtemp(prefix="lidarslam-bench-"))
    db_url = f"sqlite:///{tmp / 'bench.db'}"
    server = Server(db_url, *(["--no-worker"] if args.only_accept else []))
    try:
        n_live = int(10 * args.seconds)
        live: list[dict[str, Any]] = []
        flat2d: dict[str, Any] = {}
        if not args.only_accept:
            # Live sessions first, on an idle worker (the load runs below leave it a backlog).
            sb, sp = scan_bodies(max(n_live, 100))
            live.append(
                pose_latency(server.url, db_url, "lidar2d", sp, sb[:n_live], "application/octet-stream", 10.0)
            )
            if STRAY.exists():
                step = 6  # 60 Hz capture -> 10 Hz, like the seed's uploads
                from lidarslam.io.depth_registry import read_capture

                cap = read_capture(STRAY)
                sub = [
                    encode_depth(
                        i,
                        cap.frames[i * step].depth,
                        cap.frames[i * step].confidence,
                        cap.frames[i * step].stamp,
                    )
                    for i in range(min(30, n_live, len(cap.frames) // step))
                ]
                live.append(
                    pose_latency(
                        server.url, db_url, "depth", params, sub, "application/x-lidarslam-depth", 10.0
                    )
                )
            flat2d = end_to_end(server.url, sp, sb)
        paced = run_clients(server.url, params, bodies, 10, args.seconds, 10.0)
        flat = run_clients(server.url, params, bodies, 10, args.seconds, 0.0)
        if args.only_accept:
            print(paced, flat)
            return 0
    finally:
        server.close()
    lines = [
        f"`{' '.join(['.venv/bin/python', 'benchmarks/bench_service.py', *(argv or sys.argv[1:])])}` on "
        f"{platform.node()} ({os.cpu_count()} cores, load average {load0:.1f} before / {os.getloadavg()[0]:.1f} after"
        " the run: the machine is shared, figures are lower bounds), SQLite, `lidarslam serve` with its worker"
        " process; "
        f"depth frames: {source}, 256x192 uint16 binary uploads (~{len(bodies[0]) // 1024} KiB).",
        "",
        "| load | clients | frames/s accepted | p50 ms | p95 ms | p99 ms | errors | lost |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in (("10 phones at 10 Hz", paced), ("10 clients flat out", flat)):
        lines.append(
            f"| {name} | {r['clients']} | {r['fps']:.0f} | {r['p50']:.1f} | {r['p95']:.1f} | "
            f"{r['p99']:.1f} | {r['errors']} | {r['lost']} |"
        )
    if flat2d:
        lines += [
            "",
            f"2D capture of {flat2d['frames']} simulated RPLIDAR A2 scans (800 beams) sent as fast as accepted "
            f"by one client: {flat2d['upload_fps']:.0f} frames/s uploaded, {flat2d['e2e_fps']:.0f} frames/s "
            "uploaded and mapped (last pose committed).",
        ]
    lines += [
        "",
        "| live 10 Hz session | frames | upload -> pose committed p50 ms | p95 ms | max ms | frame errors |",
        "|---|---|---|---|---|---|",
    ]
    for r in live:
        lines.append(
            f"| {r['kind']} | {r['frames']} | {r['p50']:.0f} | {r['p95']:.0f} | {r['max']:.0f} | "
            f"{r['errors']} |"
        )
    lines += [
        "",
        "Uploads are acknowledged only after their commit (group commit by one writer thread, SQLite"
        " `synchronous=FULL`); `lost` compares every session's acknowledged frames with what the server holds."
        " The live depth latency is the 3D mapper's own pace on this machine (a frame takes longer than the 100 ms"
        " between uploads, so the worker works through a growing queue, in order), not the service's.",
    ]
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        text = DOC.read_text(encoding="utf-8") if DOC.exists() else "# Benchmarks\n"
        start = text.find(SECTION)
        if start < 0:
            text = text.rstrip() + "\n\n" + SECTION + "\n"
            start = text.find(SECTION)
        nxt = text.find("\n## ", start + len(SECTION))
        tail = text[nxt + 1 :] if nxt >= 0 else ""
        DOC.write_text(text[:start] + SECTION + "\n\n" + body.strip() + "\n\n" + tail, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
