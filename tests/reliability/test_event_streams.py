"""Open event streams (issue 14, item 5): 200 sockets ``GET …/events`` that never read took other sessions' status
from 41 ms to 6.4 s median (21.6 s max) and an upload to 3.5 s: every stream polled the database every 20 ms from
the thread pool. Now streams are capped per session and per client address, and one notifier per process watches
the sessions that have streams (one query per 20 ms in all), waking a stream only when its session changed.

Against a real server on loopback, with bare sockets that send the request and never read the stream.
"""

from __future__ import annotations

import contextlib
import socket
import statistics
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from reliability_helpers import auth, binary_headers, lidar_session_body, scan_binary, sim_scans, start_server

SOCKETS = 200
SESSIONS = 10
STATS: dict[str, Any] = {}


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Any]:
    srv = start_server(f"sqlite:///{tmp_path / 'sse.db'}", tmp_path)
    try:
        yield srv
    finally:
        srv.stop()


def open_stream(port: int, sid: str, token: str) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.sendall(f"GET /api/v1/sessions/{sid}/events HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {token}"
                 "\r\nAccept: text/event-stream\r\n\r\n".encode())  # fmt: skip
    return sock


def status_line(sock: socket.socket) -> int:
    sock.settimeout(10)
    data = b""
    with contextlib.suppress(OSError):
        while b"\r\n" not in data:
            got = sock.recv(64)
            if not got:
                break
            data += got
    return int(data.split(b" ", 2)[1]) if data.startswith(b"HTTP/1.1") else 0


def test_streams_that_never_read_do_not_starve_the_server(server: Any) -> None:
    sensor, scans = sim_scans(21)
    socks: list[socket.socket] = []
    with httpx.Client(base_url=server.url, timeout=60) as http:
        victim = http.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
        others = [http.post("/api/v1/sessions", json={"kind": "depth"}).json() for _ in range(SESSIONS)]
        try:
            for i in range(SOCKETS):
                o = others[i % SESSIONS]
                socks.append(open_stream(server.port, o["id"], o["token"]))
            codes = [status_line(s) for s in socks]  # the head only; the streams themselves are never read
            time.sleep(1.0)
            status_s, upload_s = [], []
            for i, scan in enumerate(scans[:20]):
                t0 = time.monotonic()
                res = http.get(f"/api/v1/sessions/{victim['id']}", headers=auth(victim["token"]))
                status_s.append(time.monotonic() - t0)
                assert res.status_code == 200, res.text[:200]
                t0 = time.monotonic()
                res = http.post(f"/api/v1/sessions/{victim['id']}/frames", content=scan_binary(i, scan),
                                headers=binary_headers(victim["token"]))  # fmt: skip
                upload_s.append(time.monotonic() - t0)
                assert res.status_code == 200, res.text[:200]
            refused = http.get(f"/api/v1/sessions/{others[0]['id']}/events", headers=auth(others[0]["token"]))
        finally:
            for s in socks:
                s.close()
        time.sleep(0.5)  # the closed streams give their places back
        again = http.get(f"/api/v1/sessions/{others[0]['id']}/events", params={"follow": "false"},
                         headers=auth(others[0]["token"]))  # fmt: skip
    STATS.update(streams_open=codes.count(200), refused_429=codes.count(429),
                 status_median_ms=round(1000 * statistics.median(status_s), 1),
                 status_max_ms=round(1000 * max(status_s), 1),
                 upload_max_ms=round(1000 * max(upload_s), 1))  # fmt: skip
    assert codes.count(200) == 32 and codes.count(429) == SOCKETS - 32, STATS
    assert refused.status_code == 429 and refused.json()["status"] == 429, refused.text[:200]
    assert again.status_code == 200 and "event: status" in again.text, again.text[:200]
    assert statistics.median(status_s) < 0.1 and max(upload_s) < 0.5, STATS
