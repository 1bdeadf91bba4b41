"""Throughput and latency of the mapping service on this machine (SQLite, server + worker processes).

    .venv/bin/python benchmarks/bench_service.py            # rewrites '## Mapping service' in docs/BENCHMARKS.md
    .venv/bin/python benchmarks/bench_service.py --quick    # shorter, prints only

(1) ten simulated phones, each its own depth session, uploading 256x192 depth frames at 10 Hz (the seed's
    interval) for D seconds: accepted frames/s, upload latency p50/p95/p99, errors, frames lost;
(2) the same ten clients as fast as the server accepts: the saturation rate;
(3) the live map of one 10 Hz session, as a viewer sees it: a client on the event stream records when each
    ``mapdelta`` arrives; the map's age is that time minus the upload time (request sent) of the newest frame the
    delta includes, p50/p95/max, and per frame the time until a delta including it arrived. Captures: the real
    Hokuyo log ../shared/data/lidar2d/hokuyo-urg-mines (10 Hz), the iPhone capture stray-office-a (60 Hz, every
    6th frame: 10 Hz) and a simulated depth camera (box room, 128x96). The 3D mapper's own time per frame
    (in a single-threaded process, like the worker) is measured apart: above 100 ms it cannot keep up with 10 Hz
    and the map's age grows with the queue, whatever the service does.
Frames of (1)-(2) are the real iPhone capture ../shared/data/depth/stray-office-a when present, else synthetic.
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

from docsections import replace_section

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "BENCHMARKS.md"
SECTION = "## Mapping service"
STRAY = ROOT.parent / "shared" / "data" / "depth" / "stray-office-a"
MINES = ROOT.parent / "shared" / "data" / "lidar2d" / "hokuyo-urg-mines" / "exp1.dat"
SINGLE_THREADED = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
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


def wait_ready(url: str, proc: subprocess.Popen[bytes], timeout_s: float = 60.0) -> None:
    """Until ``url``'s ``/readyz`` answers 200; the process killed and RuntimeError after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("server did not start")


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
            *extra,
        ]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_ready(self.url, self.proc)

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


class EventClient(threading.Thread):
    """Reads a session's event stream like the viewer: (arrival wall time, seq, full) of every ``mapdelta``."""

    def __init__(self, url: str, sid: str, token: str, last_seq: int, timeout_s: float) -> None:
        super().__init__(daemon=True)
        self.req = (f"{url}/api/v1/sessions/{sid}/events", {"Authorization": f"Bearer {token}"})
        self.last_seq, self.timeout_s = last_seq, timeout_s
        self.deltas: list[tuple[float, int, bool]] = []
        self.connected = threading.Event()

    def run(self) -> None:
        import json

        path, headers = self.req
        with httpx.stream("GET", path, headers=headers, params={"max_s": self.timeout_s}, timeout=None) as res:
            self.connected.set()
            event = ""
            for line in res.iter_lines():
                if line.startswith("event: "):
                    event = line[7:]
                elif line.startswith("data: ") and event == "mapdelta":
                    now = time.time()
                    msg = json.loads(line[6:])
                    self.deltas.append((now, int(msg["seq"]), bool(msg["full"])))
                    if msg["seq"] >= self.last_seq:
                        return


def map_age(
    url: str, db_url: str, kind: str, params: dict[str, Any], bodies: list[bytes], ctype: str, rate_hz: float
) -> dict[str, Any]:
    """One live session at rate_hz with a client on its event stream: the age of the map the client holds."""
    from sqlalchemy import create_engine, text

    n = len(bodies)
    with httpx.Client(base_url=url, timeout=30) as c:
        body = c.post("/api/v1/sessions", json={"kind": kind, "name": "live", **params}).json()
        sid, h = body["id"], {"Authorization": f"Bearer {body['token']}", "Content-Type": ctype}
        viewer = EventClient(url, sid, body["token"], n - 1, timeout_s=n / rate_hz + 300)
        viewer.start()
        viewer.connected.wait(30)
        sent: list[float] = []
        t0 = time.monotonic()
        for i, b in enumerate(bodies):
            delay = t0 + i / rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            sent.append(time.time())
            assert c.post(f"/api/v1/sessions/{sid}/frames", content=b, headers=h).status_code == 200
        viewer.join(timeout=n / rate_hz + 300)
    engine = create_engine(db_url)
    with engine.connect() as conn:
        rows = conn.execute(
            text(
                "SELECT p.seq, p.processed_at, p.processed_at - f.received_at FROM poses p JOIN frames f"
                " ON f.session_id = p.session_id AND f.seq = p.seq WHERE p.session_id = :s"
            ),
            {"s": sid},
        ).all()
        errs = conn.execute(
            text("SELECT count(*) FROM poses WHERE session_id = :s AND error IS NOT NULL"), {"s": sid}
        ).scalar()
    engine.dispose()
    commit = np.array([r[2] for r in rows]) * 1000
    committed_at = {int(r[0]): float(r[1]) for r in rows}
    ages = np.array([(t - sent[seq]) * 1000 for t, seq, _ in viewer.deltas])
    # The service's delivery alone: the delta's commit (with its poses) until the client has it.
    delivery = np.array([(t - committed_at[seq]) * 1000 for t, seq, _ in viewer.deltas if seq in committed_at])
    # Per frame: how long until the client held a map including it (the first delta with seq >= the frame's).
    shown, k = [], 0
    for i in range(n):
        while k < len(viewer.deltas) and viewer.deltas[k][1] < i:
            k += 1
        if k < len(viewer.deltas):
            shown.append((viewer.deltas[k][0] - sent[i]) * 1000)
    per_frame = np.array(shown)
    return {
        "kind": kind,
        "frames": n,
        "updates": len(viewer.deltas),
        "fulls": sum(full for _, _, full in viewer.deltas),
        "complete": bool(viewer.deltas) and viewer.deltas[-1][1] == n - 1,
        "age_p50": float(np.median(ages)),
        "age_p95": float(np.percentile(ages, 95)),
        "age_max": float(ages.max()),
        "frame_p95": float(np.percentile(per_frame, 95)),
        "frame_max": float(per_frame.max()),
        "commit_p50": float(np.median(commit)),
        "commit_p95": float(np.percentile(commit, 95)),
        "delivery_p50": float(np.median(delivery)),
        "delivery_p95": float(np.percentile(delivery, 95)),
        "errors": int(errs or 0),
    }


def mines_bodies(n: int) -> tuple[list[bytes], dict[str, Any], str]:
    """The real 10 Hz Hokuyo log (first n scans), else the simulated RPLIDAR office; (bodies, params, source)."""
    if not MINES.exists():
        bodies, params = scan_bodies(n)
        return bodies, params, "simulated RPLIDAR A2 (800 beams)"
    from lidarslam.io.registry import read_scans
    from lidarslam.service.codec import ScanUpload

    scans = read_scans(MINES)[:n]
    T = scans[0].T_base_laser
    params = {
        "angles": scans[0].angles.tolist(),
        "range_min": scans[0].range_min,
        "range_max": scans[0].range_max,
        "T_base_laser": [T.x, T.y, T.theta],
    }
    bodies = [
        ScanUpload(
            i, s.stamp, s.ranges.astype(np.float32), None, tuple(s.odom.as_vector()) if s.odom else None
        ).encode()
        for i, s in enumerate(scans)
    ]
    return bodies, params, "hokuyo-urg-mines (Hokuyo URG-04LX, 682 beams, 10 Hz)"


def stray_10hz(n: int) -> list[Any]:
    from lidarslam.io.depth_registry import read_capture

    cap = read_capture(STRAY)
    return [cap.frames[i * 6] for i in range(min(n, len(cap.frames) // 6))]  # 60 Hz capture -> 10 Hz


def sim_depth(n: int) -> list[Any]:
    from lidarslam.sim.depth_camera import synthetic_frames

    return synthetic_frames(n, shape=(96, 128), rate_hz=10.0)


def depth_session(frames: list[Any]) -> tuple[list[bytes], dict[str, Any]]:
    K = frames[0].K
    h, w = frames[0].shape
    params = {"width": w, "height": h, "intrinsics": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}}
    bodies = [encode_depth(i, np.nan_to_num(f.depth, nan=0.0), f.confidence, f.stamp) for i, f in enumerate(frames)]
    return bodies, params


def _mapper_ms(which: str, n: int, out: Any) -> None:
    from lidarslam.depth3d.mapper import Mapper3D

    frames = stray_10hz(n) if which == "stray" else sim_depth(n)
    mapper = Mapper3D()
    times = []
    for f in frames:
        t0 = time.perf_counter()
        mapper.add_frame(f)
        times.append((time.perf_counter() - t0) * 1000)
    out.put(times)


def mapper_ms(which: str, n: int) -> dict[str, float]:
    """The 3D mapper's own ms per frame on these frames, in a fresh single-threaded process like the worker."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    saved = {k: os.environ.get(k) for k in SINGLE_THREADED}
    os.environ.update(SINGLE_THREADED)
    try:
        q = ctx.Queue()
        proc = ctx.Process(target=_mapper_ms, args=(which, n, q))
        proc.start()
        times = np.array(q.get(timeout=900))
        proc.join()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return {
        "p50": float(np.median(times)),
        "p95": float(np.percentile(times, 95)),
        "max": float(times.max()),
        "over": int((times > 100).sum()),
        "frames": len(times),
    }


def warm_up(url: str, db_url: str) -> dict[str, float]:
    """A short 2D and a short depth session through the fresh worker; the first frame's upload -> pose committed,
    ms, per kind (the cold start: imports, kernel compiles), then both sessions are deleted."""
    from sqlalchemy import create_engine, text

    sb, sp = scan_bodies(3)
    db_, dp = depth_session(sim_depth(3))
    out: dict[str, float] = {}
    engine = create_engine(db_url)
    with httpx.Client(base_url=url, timeout=30) as c:
        for kind, params, bodies, ctype in (
            ("lidar2d", sp, sb, "application/octet-stream"),
            ("depth", dp, db_, "application/x-lidarslam-depth"),
        ):
            body = c.post("/api/v1/sessions", json={"kind": kind, "name": "warm-up", **params}).json()
            sid, h = body["id"], {"Authorization": f"Bearer {body['token']}", "Content-Type": ctype}
            for b in bodies:
                assert c.post(f"/api/v1/sessions/{sid}/frames", content=b, headers=h).status_code == 200
            deadline = time.monotonic() + 300
            while c.get(f"/api/v1/sessions/{sid}", headers=h).json()["frames_processed"] < len(bodies):
                assert time.monotonic() < deadline, "the worker never processed the warm-up session"
                time.sleep(0.1)
            with engine.connect() as conn:
                out[kind] = 1000 * float(
                    conn.execute(
                        text(
                            "SELECT p.processed_at - f.received_at FROM poses p JOIN frames f ON f.session_id ="
                            " p.session_id AND f.seq = p.seq WHERE p.session_id = :s AND p.seq = 0"
                        ),
                        {"s": sid},
                    ).scalar()
                    or 0.0
                )
            c.delete(f"/api/v1/sessions/{sid}", headers=h)
    engine.dispose()
    return out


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


def live_runs(
    server: Server, db_url: str, n_live: int, skip_mapper_timing: bool
) -> tuple[dict[str, float], list[dict[str, Any]], list[tuple[str, dict[str, float]]], dict[str, Any]]:
    """The worker's cold start, the live sessions (2D, depth), the 3D mapper alone and the 2D end-to-end rate."""
    # Live sessions first, on an idle worker (the load runs below leave it a backlog), once the worker
    # has loaded both pipelines (a cold worker's first frame waits for imports and compiles: timed apart).
    cold = warm_up(server.url, db_url)
    live: list[dict[str, Any]] = []
    mapper: list[tuple[str, dict[str, float]]] = []
    mb, mp_, live_source = mines_bodies(n_live)
    live.append(map_age(server.url, db_url, "lidar2d", mp_, mb, "application/octet-stream", 10.0))
    live[-1]["capture"] = live_source.split(" (")[0]
    captures = [("simulated box room 128x96", sim_depth(n_live))]
    if STRAY.exists():
        captures.insert(0, ("stray-office-a 256x192", stray_10hz(n_live)))
    for name, dframes in captures:
        db_, dp = depth_session(dframes)
        live.append(map_age(server.url, db_url, "depth", dp, db_, "application/x-lidarslam-depth", 10.0))
        live[-1]["capture"] = name
    if not skip_mapper_timing:
        for name, which in (("stray-office-a 256x192", "stray"), ("simulated box room 128x96", "sim")):
            if which == "stray" and not STRAY.exists():
                continue
            mapper.append((name, mapper_ms(which, n_live)))
    sb, sp = scan_bodies(100)
    return cold, live, mapper, end_to_end(server.url, sp, sb)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--only-accept", action="store_true", help="only the upload loads, server without worker")
    ap.add_argument("--skip-mapper-timing", action="store_true", help="do not time the 3D mapper alone")
    args = ap.parse_args(argv)
    if args.quick:
        args.seconds, args.no_write = 3.0, True
    load0 = os.getloadavg()[0]
    started = time.strftime("%Y-%m-%d %H:%M", time.gmtime())
    frames, params, source = depth_frames(60)
    bodies = [encode_depth(i, d, c, s) for i, (d, c, s) in enumerate(frames)]
    tmp = Path(tempfile.mkdtemp(prefix="lidarslam-bench-"))
    db_url = f"sqlite:///{tmp / 'bench.db'}"
    server = Server(db_url, *(["--no-worker"] if args.only_accept else []))
    try:
        n_live = int(10 * args.seconds)
        live: list[dict[str, Any]] = []
        mapper: list[tuple[str, dict[str, float]]] = []
        flat2d: dict[str, Any] = {}
        cold: dict[str, float] = {}
        if not args.only_accept:
            cold, live, mapper, flat2d = live_runs(server, db_url, n_live, args.skip_mapper_timing)
        paced = run_clients(server.url, params, bodies, 10, args.seconds, 10.0)
        flat = run_clients(server.url, params, bodies, 10, args.seconds, 0.0)
        if args.only_accept:
            print(paced, flat)
            return 0
    finally:
        server.close()
    lines = [
        f"`{' '.join(['.venv/bin/python', 'benchmarks/bench_service.py', *(argv or sys.argv[1:])])}` on "
        f"{platform.node()} at {started} UTC ({os.cpu_count()} cores, load average {load0:.1f} before /"
        f" {os.getloadavg()[0]:.1f} after"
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
        "Live map of one 10 Hz session (a client on the event stream, `mapdelta` events appended as the viewer does):"
        " age = arrival of a map update minus the upload of the newest frame it includes; frame -> shown = upload of"
        " each frame until the client holds a map including it; upload -> committed = the frame's upload until its"
        " pose and map delta are committed (worker pick-up, mapping, commit; from the database); committed -> client"
        " = the rest, the service's delivery.",
        "",
        "| capture | kind | frames | map updates (full) | age p50 ms | p95 ms | max ms | frame -> shown p95 ms"
        " | upload -> committed p50 ms | p95 ms | committed -> client p50 ms | p95 ms | frame errors |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in live:
        lines.append(
            f"| {r['capture']} | {r['kind']} | {r['frames']} | {r['updates']} ({r['fulls']}) | {r['age_p50']:.0f} | "
            f"{r['age_p95']:.0f} | {r['age_max']:.0f} | {r['frame_p95']:.0f} | {r['commit_p50']:.0f} | "
            f"{r['commit_p95']:.0f} | {r['delivery_p50']:.0f} | {r['delivery_p95']:.0f} | {r['errors']} |"
            + ("" if r["complete"] else " (the last frame's update never came)")
        )
    if live:
        verdict = "; ".join(
            f"{r['capture']} {r['age_p95']:.0f} ms ({'yes' if r['age_p95'] <= 200 else 'no'})" for r in live
        )
        goal = "the map of a 10 Hz capture stays within 200 ms of the newest frame"
        lines += ["", f"Goal \"{goal}\", age p95: {verdict}."]
    if cold:
        lines += [
            "",
            f"Before these, one short session of each kind woke the fresh worker: its first frame waited "
            f"{cold['lidar2d'] / 1000:.1f} s (2D) and {cold['depth'] / 1000:.1f} s (depth) from upload to pose"
            " (the worker process was still importing the pipelines and compiling the 2D kernels).",
        ]
    if mapper:
        lines += [
            "",
            "The 3D mapper alone (`Mapper3D.add_frame`, one thread like the worker, same frames):",
            "",
            "| capture | ms/frame p50 | p95 | max | frames over 100 ms (of) |",
            "|---|---|---|---|---|",
        ]
        for name, m in mapper:
            lines.append(
                f"| {name} | {m['p50']:.0f} | {m['p95']:.0f} | {m['max']:.0f} | {m['over']} ({m['frames']}) |"
            )
        slow = [(name, m) for name, m in mapper if m["over"]]
        if slow:
            lines += [
                "",
                "The depth rows' tails are these slow frames of the mapper ("
                + "; ".join(f"{n}: {m['over']} frames over 100 ms, the slowest {m['max']:.0f} ms" for n, m in slow)
                + "): the frames behind one wait in the queue, so the map falls behind by about as long and catches"
                " up at the mapper's pace; the service's own part (committed -> client) stays as above.",
            ]
    lines += [
        "",
        "Uploads are acknowledged only after their commit (group commit by one writer thread, SQLite"
        " `synchronous=FULL`); `lost` compares every session's acknowledged frames with what the server holds."
        " The map's age is the worker's pick-up (it polls every 20 ms when idle), the pipeline's time on the frame,"
        " the commit, and the event stream's poll (20 ms); where the 3D mapper takes more than the 100 ms between"
        " frames, the queue and so the age grow with the session: that is the mapper's pace, not the service's."
        " Two workers on PostgreSQL mapping two sessions at the same time is shown by"
        " `tests/service/test_postgres.py::test_two_workers_process_two_sessions_in_parallel` (each worker commits"
        " frames while the other does), not timed here.",
    ]
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        replace_section(DOC, SECTION, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
