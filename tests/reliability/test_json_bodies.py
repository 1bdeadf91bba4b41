"""JSON frame bodies (issue 14, item 4): they were parsed on the event loop, whole, whatever they held: three clients
posting 15 MB JSON bodies in a loop took ``/healthz`` from ~80 ms to 6.5 s median, and a 12 MB ``[{},{},…]`` cost
~270 MB RSS. Now a body holding more values than a scan can is refused before parsing, and parsing runs off the loop.

Against a real server on loopback: ``/healthz`` latency and the server's RSS while the bodies arrive.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from reliability_helpers import auth, lidar_session_body, rss_mb, sim_scans, start_server

ATTACK_S = 5.0
STATS: dict[str, Any] = {}


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Any]:
    srv = start_server(f"sqlite:///{tmp_path / 'json.db'}", tmp_path)
    try:
        yield srv
    finally:
        srv.stop()


def healthz_latencies(url: str, stop: threading.Event) -> list[float]:
    out = []
    with httpx.Client(base_url=url, timeout=60) as http:
        while not stop.is_set():
            t0 = time.monotonic()
            http.get("/healthz")
            out.append(time.monotonic() - t0)
            time.sleep(0.05)
    return out


def test_big_json_bodies_are_refused_unparsed_and_off_the_loop(server: Any) -> None:
    sensor, _ = sim_scans(1)
    ranges_body = b'{"seq": 0, "stamp": 0.0, "ranges": [' + b"0.0," * (15 * 2**20 // 4 - 20) + b"0.0]}"
    objects_body = b"[" + b"{}," * (12 * 2**20 // 3) + b"{}]"
    with httpx.Client(base_url=server.url, timeout=60) as http:
        sessions = [http.post("/api/v1/sessions", json=lidar_session_body(sensor)).json() for _ in range(4)]
        baseline = healthz_latencies_for(server.url, 1.0)
        base_rss = rss_mb(server.proc.pid)
    replies: list[tuple[int, str]] = []
    peak = [base_rss]
    stop = threading.Event()

    def attack(body: bytes, session: dict[str, str]) -> None:  # each its own session: a buffer share each
        with httpx.Client(base_url=server.url, timeout=60) as http:
            while not stop.is_set():
                res = http.post(f"/api/v1/sessions/{session['id']}/frames", content=body,
                                headers={**auth(session["token"]), "Content-Type": "application/json"})  # fmt: skip
                replies.append((res.status_code, res.text[:200]))

    def poll_rss() -> None:
        while not stop.wait(0.05):
            peak[0] = max(peak[0], rss_mb(server.proc.pid))

    bodies = (ranges_body, ranges_body, ranges_body, objects_body)
    threads = [threading.Thread(target=attack, args=(b, s)) for b, s in zip(bodies, sessions, strict=True)]
    threads.append(threading.Thread(target=poll_rss))
    for t in threads:
        t.start()
    try:
        time.sleep(0.5)
        during = healthz_latencies_for(server.url, ATTACK_S)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=60)
    STATS.update(bodies=len(replies), healthz_median_ms=round(1000 * statistics.median(during), 1),
                 healthz_max_ms=round(1000 * max(during), 1), baseline_ms=round(1000 * statistics.median(baseline), 1),
                 rss_base_mb=round(base_rss), rss_peak_mb=round(peak[0]))  # fmt: skip
    assert replies and all(code == 413 and '"field":"body"' in text for code, text in replies), replies[:3]
    assert statistics.median(during) < 0.5, STATS
    assert peak[0] - base_rss < 200, STATS


def healthz_latencies_for(url: str, seconds: float) -> list[float]:
    stop = threading.Event()
    timer = threading.Timer(seconds, stop.set)
    timer.start()
    try:
        return healthz_latencies(url, stop)
    finally:
        timer.cancel()


def test_a_scan_of_the_largest_size_is_still_accepted_as_json(server: Any) -> None:
    """100 000 beams with their angles (the beam limit): within the value limit, parsed and stored."""
    import math

    n = 100_000
    with httpx.Client(base_url=server.url, timeout=60) as http:
        session = http.post("/api/v1/sessions", json={"kind": "lidar2d", "range_max": 40.0}).json()
        angles = [-math.pi + 2 * math.pi * i / n for i in range(n)]
        scan = {"seq": 0, "stamp": 0.0, "ranges": [1.5] * n, "angles": angles, "odom": [0, 0, 0]}
        res = http.post(f"/api/v1/sessions/{session['id']}/frames", headers=auth(session["token"]), json=scan)
    assert res.status_code == 200, res.text[:300]
