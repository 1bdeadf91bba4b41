"""JSON frame bodies (issue 14, item 4): they were parsed on the event loop, whole, whatever they held: three clients
posting 15 MB JSON bodies in a loop took ``/healthz`` from ~80 ms to 6.5 s median, and a 12 MB ``[{},{},…]`` cost
~270 MB RSS. Now a body holding more values than a scan can is refused before parsing, and parsing runs off the loop;
and a JSON body longer than a scan's values can take (8 002 560 bytes) is refused from its headers, never received:
receiving 15 MB bodies in a loop on the event loop was the cost left (another client's p95 61-134 ms).

Against a real server on loopback: ``/healthz`` latency and the server's RSS while the bodies arrive; the headers'
refusal with bare sockets that never send the body, and through the middleware itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import statistics
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from reliability_helpers import auth, lidar_session_body, rss_mb, sim_scans, start_server

from lidarslam.service.security import BodyLimitMiddleware, Message, Scope
from lidarslam.service.settings import Limits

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
                replies.append((res.status_code, res.text))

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
    assert replies and all(code == 413 and json.loads(text)["field"] == "body" for code, text in replies), replies[:3]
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


# ---------------------------------------------------------------- JSON bodies too long to be a scan: never read


def post_head(port: int, sid: str, token: str, length_header: str) -> socket.socket:
    """A socket that has sent the head of a JSON ``POST …/frames`` (``length_header``: Content-Length or chunked)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.sendall(f"POST /api/v1/sessions/{sid}/frames HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {token}"
                 f"\r\nContent-Type: application/json\r\n{length_header}\r\n\r\n".encode())  # fmt: skip
    return sock


def reply_within(sock: socket.socket, timeout_s: float) -> bytes:
    """What the server answered within ``timeout_s`` (until it closed the connection), b"" if nothing."""
    sock.settimeout(timeout_s)
    data = b""
    with contextlib.suppress(OSError):
        while got := sock.recv(65536):
            data += got
    return data


def test_a_json_body_too_long_for_a_scan_is_refused_from_its_headers(server: Any) -> None:
    """A JSON scan holds at most 2 x 100 000 + 64 values; at 40 bytes a value, a JSON body declaring more than
    8 002 560 bytes cannot be one. It is answered 413 from the headers alone (none of its body is sent here); a
    chunked body without Content-Length as soon as its count passes the limit. Before: the server waited for the
    15 MB (then counted its values), and for these bodies that never come, answered 408 after 10 s idle."""
    sensor, _ = sim_scans(1)
    with httpx.Client(base_url=server.url, timeout=30) as http:
        session = http.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    declared = post_head(server.port, session["id"], session["token"], f"Content-Length: {15 * 2**20}")
    chunked = post_head(server.port, session["id"], session["token"], "Transfer-Encoding: chunked")
    try:
        t0 = time.monotonic()
        from_headers = reply_within(declared, 5.0)
        headers_s = time.monotonic() - t0
        chunk = b"0.0," * (2**20 // 4)
        with contextlib.suppress(OSError):  # refused and closed part-way: the rest is not read
            for _ in range(9):  # 9 MiB: past the JSON limit, within the 16 MiB of any other body
                chunked.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
        cut = reply_within(chunked, 5.0)
    finally:
        declared.close()
        chunked.close()
    assert from_headers.startswith(b"HTTP/1.1 413") and headers_s < 5.0, from_headers[:300]
    error = json.loads(from_headers.split(b"\r\n\r\n", 1)[1])
    assert error["status"] == 413 and error["field"] == "body", error
    assert "JSON body of 15728640 bytes exceeds the limit of 8002560 bytes" in error["error"], error
    assert cut.startswith(b"HTTP/1.1 413") and b"JSON body exceeds the limit of 8002560" in cut, cut[:300]


def test_the_json_limit_holds_a_pretty_printed_scan_of_the_largest_size() -> None:
    """The bound is generous: the largest scan (100 000 beams and their angles), pretty-printed (indent 4), each
    value of the longest float text there is, fits under it; and the middleware refuses a larger JSON body
    without calling ``receive`` once (no byte of it read), while another content type keeps the 16 MiB limit."""
    limits = Limits()
    longest = -2.2250738585072014e-308  # 24 characters, the longest repr of a float64
    n = limits.max_beams
    scan = {"seq": limits.max_seq, "stamp": longest, "ranges": [longest] * n, "angles": [longest] * n,
            "odom": [longest] * 3}  # fmt: skip
    pretty = json.dumps(scan, indent=4).encode()
    assert len(pretty) <= limits.max_json_body_bytes == 8_002_560 < limits.max_body_bytes, len(pretty)

    async def refused(content_type: bytes, size: int) -> tuple[int | None, int]:
        reads, status = 0, None

        async def receive() -> Message:
            nonlocal reads
            reads += 1
            return {"type": "http.request", "body": b"", "more_body": False}

        async def send(message: Message) -> None:
            nonlocal status
            status = message.get("status", status)

        async def app(_scope: Scope, recv: Any, snd: Any) -> None:
            await recv()
            await snd({"type": "http.response.start", "status": 200, "headers": []})
            await snd({"type": "http.response.body", "body": b""})

        mw = BodyLimitMiddleware(app, limits.max_body_bytes, max_json_bytes=limits.max_json_body_bytes)
        scope = {"type": "http", "method": "POST", "path": "/x", "client": ("127.0.0.1", 1),
                 "headers": [(b"content-type", content_type), (b"content-length", str(size).encode())]}  # fmt: skip
        await mw(scope, receive, send)
        return status, reads

    assert asyncio.run(refused(b"application/json", 15 * 2**20)) == (413, 0)
    assert asyncio.run(refused(b"application/json; charset=utf-8", limits.max_json_body_bytes + 1)) == (413, 0)
    assert asyncio.run(refused(b"application/octet-stream", 15 * 2**20)) == (200, 1)  # an LS2D or depth frame
