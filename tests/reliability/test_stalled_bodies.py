"""Stalled and slow request bodies (issue 14, item 1): bodies that stop arriving must not hold the server's upload
buffer, a request without a valid token must not get any of it, and one client must not take all of it.

Against a real server process (uvicorn on loopback) with bare sockets, as an attacker sends them; the buffer's
accounting per client is also driven directly through the ASGI middleware.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import statistics
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from reliability_helpers import binary_headers, lidar_session_body, scan_binary, sim_scans, start_server

from lidarslam.service.security import BodyLimitMiddleware, Message, Refusal, Scope

MIB = 2**20
BODY = 16 * MIB  # the default per-request limit
ATTACKS: dict[str, Any] = {}  # read by benchmarks/soak.py through LIDARSLAM_STALL_STATS


class Staller:
    """A socket that POSTs ``declared`` bytes, sends ``sent`` of them and then goes silent (kept open)."""

    def __init__(self, port: int, path: str, token: str | None, declared: int, sent: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        auth = f"Authorization: Bearer {token}\r\n" if token else ""
        self.head = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{auth}Content-Type: application/octet-stream\r\n"
                     f"Content-Length: {declared}\r\n\r\n").encode()  # fmt: skip
        self.sent_target = sent
        self.sent = 0
        self.thread = threading.Thread(target=self._send, daemon=True)
        self.thread.start()

    def _send(self) -> None:
        chunk = b"\0" * MIB
        try:
            self.sock.sendall(self.head)
            while self.sent < self.sent_target:
                n = min(MIB, self.sent_target - self.sent)
                self.sock.sendall(chunk[:n])
                self.sent += n
        except OSError:
            pass  # refused and closed by the server, or the send buffer stayed full: the server is not reading

    def reply(self, timeout_s: float) -> bytes:
        """What the server answered before closing the connection, within ``timeout_s`` (b"" if nothing)."""
        self.sock.settimeout(timeout_s)
        data = b""
        with contextlib.suppress(OSError):
            while got := self.sock.recv(65536):
                data += got
        return data

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()


@pytest.fixture
def server(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Any]:
    env = getattr(request, "param", None) or {}
    srv = start_server(f"sqlite:///{tmp_path / 'stall.db'}", tmp_path, env=env)
    try:
        yield srv
    finally:
        srv.stop()


def upload_latencies(http: httpx.Client, session: dict[str, str], scans: list[Any], start: int) -> list[float]:
    """Upload the scans one by one, each asserted acknowledged; returns their latencies (s)."""
    out = []
    for i, scan in enumerate(scans):
        t0 = time.monotonic()
        res = http.post(f"/api/v1/sessions/{session['id']}/frames", content=scan_binary(start + i, scan),
                        headers=binary_headers(session["token"]))  # fmt: skip
        out.append(time.monotonic() - t0)
        assert res.status_code == 200, (res.status_code, res.text[:300])
    return out


def p95(values: list[float]) -> float:
    return sorted(values)[max(0, round(0.95 * len(values)) - 1)]


def test_stalled_bodies_without_a_token_take_no_buffer(server: Any) -> None:
    """The attack of the issue: four sockets, no token, a 16 MiB body each, all but the last byte, then silence.
    Before: every other upload and session creation answered 503 while the sockets stayed open."""
    sensor, scans = sim_scans(21)
    with httpx.Client(base_url=server.url, timeout=30) as http:
        victim = http.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
        before = upload_latencies(http, victim, scans[:1], 0)
        path = f"/api/v1/sessions/{'ab' * 16}/frames"  # any id: nobody's session
        stallers = []
        try:
            for _ in range(4):  # one after the other: each has sent all it will before the next starts
                stallers.append(Staller(server.port, path, None, BODY, BODY - 1))
                stallers[-1].thread.join(timeout=15)
            time.sleep(2.0)  # the kernel's socket buffers hold MBs: let the server read what was sent
            during = upload_latencies(http, victim, scans[1:], 1)
            created = http.post("/api/v1/sessions", json=lidar_session_body(sensor))
            assert created.status_code == 201, (created.status_code, created.text[:300])
            replies = [s.reply(5.0) for s in stallers]
        finally:
            for s in stallers:
                s.close()
    assert all(r.startswith(b"HTTP/1.1 401") for r in replies), [r[:80] for r in replies]
    ATTACKS["stalled anonymous 16 MiB bodies"] = {"sockets": 4, "upload_p95_ms": round(1000 * p95(during), 1),
                                                 "upload_median_ms": round(1000 * statistics.median(during), 1),
                                                 "first_ms": round(1000 * before[0], 1)}  # fmt: skip


@pytest.mark.parametrize("server", [{"LIDARSLAM_BODY_IDLE_S": "1", "LIDARSLAM_BODY_TIMEOUT_S": "6"}], indirect=True)
def test_stalled_and_dripped_bodies_are_cut_and_give_their_share_back(server: Any) -> None:
    """With valid tokens (each its own session): small uploads pass while 4 x 16 MiB are held, the stalled bodies
    are answered 408 once idle for body_idle_s, a body dripped byte by byte once body_timeout_s has passed, and
    then a big body is buffered again. Before: the stalled bodies were never answered and held the buffer."""
    sensor, scans = sim_scans(11)
    with httpx.Client(base_url=server.url, timeout=30) as http:
        victim = http.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
        owners = [http.post("/api/v1/sessions", json={"kind": "depth"}).json() for _ in range(5)]
        stallers: list[Staller] = []
        drips: list[Staller] = []
        try:
            t0 = time.monotonic()
            for o in owners[:4]:
                stallers.append(Staller(server.port, f"/api/v1/sessions/{o['id']}/frames", o["token"], BODY, BODY - 1))
                stallers[-1].thread.join(timeout=15)
            during = upload_latencies(http, victim, scans[:10], 0)
            replies = [s.reply(10.0) for s in stallers]
            cut_s = time.monotonic() - t0
            drip = Staller(server.port, f"/api/v1/sessions/{owners[4]['id']}/frames", owners[4]["token"], 100, 0)
            drips.append(drip)
            drip.thread.join(timeout=5)  # its headers are sent
            t0 = time.monotonic()
            for _ in range(30):  # one byte every 0.5 s: never idle for 1 s, never finished
                try:
                    drip.sock.sendall(b"\0")
                except OSError:
                    break
                time.sleep(0.5)
            dripped = drip.reply(10.0)
            drip_s = time.monotonic() - t0
            big = http.post(f"/api/v1/sessions/{owners[0]['id']}/frames", content=b"\0" * (15 * MIB),
                            headers=binary_headers(owners[0]["token"]))  # fmt: skip
        finally:
            for s in [*stallers, *drips]:
                s.close()
    assert all(r.startswith(b"HTTP/1.1 408") and b"no body data for 1 s" in r for r in replies), replies
    assert dripped.startswith(b"HTTP/1.1 408") and b"not complete after 6 s" in dripped, dripped
    assert 5.5 < drip_s < 12, drip_s
    assert big.status_code in (400, 422), (big.status_code, big.text[:200])  # parsed (garbage), not 503 busy
    ATTACKS["stalled 16 MiB bodies with tokens"] = {"sockets": 4, "cut_after_s": round(cut_s, 1),
                                                   "upload_p95_ms": round(1000 * p95(during), 1)}  # fmt: skip


# ---------------------------------------------------------------- the buffer's shares, through the middleware


async def _echo(scope: Scope, receive: Any, send: Any) -> None:
    body = b""
    while True:
        message = await receive()
        body += message.get("body", b"")
        if not message.get("more_body"):
            break
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": str(len(body)).encode()})


class Upload:
    """One request through the middleware, its body fed chunk by chunk by the test."""

    def __init__(self, mw: BodyLimitMiddleware, key: str, declared: int) -> None:
        self.chunks: asyncio.Queue[Message] = asyncio.Queue()
        self.status: int | None = None
        scope = {"type": "http", "method": "POST", "path": "/x", "client": (key, 1),
                 "headers": [(b"content-length", str(declared).encode()), (b"x-key", key.encode())]}  # fmt: skip
        self.task = asyncio.ensure_future(mw(scope, self.chunks.get, self._send))

    async def _send(self, message: Message) -> None:
        if message["type"] == "http.response.start":
            self.status = message["status"]

    async def feed(self, n: int, more: bool = True) -> None:
        await self.chunks.put({"type": "http.request", "body": b"\0" * n, "more_body": more})
        await asyncio.sleep(0.01)


async def _admit_by_header(scope: Scope) -> str | Refusal:
    key = dict(scope["headers"])[b"x-key"].decode()
    return Refusal(401, "no token") if key == "anonymous" else key


def test_one_client_gets_a_share_of_the_buffer_and_small_bodies_a_reserve() -> None:
    async def scenario() -> dict[str, int | None]:
        mw = BodyLimitMiddleware(_echo, max_bytes=10 * MIB, admit=_admit_by_header)  # buffer 40 MiB, 10 a client
        greedy = [Upload(mw, "session:a", 10 * MIB) for _ in range(2)]
        for u in greedy:
            await u.feed(6 * MIB)  # 12 MiB held by one client: the second body is over its share
        others = [Upload(mw, f"session:{k}", 10 * MIB) for k in "bcde"]
        for u in others[:3]:
            await u.feed(9 * MIB)
        await others[3].feed(7 * MIB - 1000)  # 40 MiB - 1000 bytes held in all: the buffer is full
        late = Upload(mw, "session:g", 10 * MIB)
        await late.feed(MIB)  # a big body beyond the buffer: refused
        small = Upload(mw, "session:f", 2000)  # a scan: within the reserve for small bodies
        await small.feed(2000, more=False)
        anonymous = Upload(mw, "anonymous", 10 * MIB)
        await anonymous.feed(1)
        await asyncio.sleep(0.05)
        out = {"greedy second": greedy[1].status, "late big": late.status, "small": small.status,
               "anonymous": anonymous.status, "held": mw.inflight}  # fmt: skip
        for u in [*greedy, *others]:
            u.task.cancel()
        await asyncio.gather(*(u.task for u in [*greedy, *others]), return_exceptions=True)
        out["held after"] = mw.inflight + sum(mw.by_client.values())
        return out

    got = asyncio.run(scenario())
    assert got == {"greedy second": 503, "late big": 503, "small": 200, "anonymous": 401, "held": 40 * MIB - 1000,
                   "held after": 0}, got  # fmt: skip


@pytest.fixture(scope="module", autouse=True)
def _write_stats() -> Iterator[None]:
    yield
    import json
    import os

    out = os.environ.get("LIDARSLAM_STALL_STATS")
    if out:
        Path(out).write_text(json.dumps(ATTACKS, indent=1, sort_keys=True))
