"""Open event streams (issue 14, item 5): 200 sockets ``GET …/events`` that never read took other sessions' status
from 41 ms to 6.4 s median (21.6 s max) and an upload to 3.5 s: every stream polled the database every 20 ms from
the thread pool. Now streams are capped per session and per client address, and one notifier per process watches
the sessions that have streams (one query per 20 ms in all), waking a stream only when its session changed.

Against a real server on loopback, with bare sockets that send the request and never read the stream.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import statistics
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from reliability_helpers import auth, binary_headers, lidar_session_body, scan_binary, sim_scans, start_server
from sqlalchemy import update
from starlette.requests import Request

from lidarslam.service import store
from lidarslam.service.api import events
from lidarslam.service.api.access import Access
from lidarslam.service.api.notifier import EventNotifier
from lidarslam.service.db import Database
from lidarslam.service.models import SessionRow
from lidarslam.service.settings import Limits
from lidarslam.service.upload_checks import UploadError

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


# ---------------------------------------------------------------- an idle stream costs no query


class _OpenRequest:
    """The one thing :func:`event_stream` asks of its request: the client never goes away."""

    async def is_disconnected(self) -> bool:
        return False


def test_an_idle_stream_queries_the_database_only_when_the_notifier_wakes_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Four streams of a session where nothing happens, held 4.5 s: after their first query (and one more when
    the notifier first sees the session) they query nothing; a committed result wakes each once, a deletion ends
    each with ``deleted``. Before: every stream queried its events and its session every 2 s (the deletion
    check), which beside 32 streams that never read was about half of the thread pool's work."""
    db = Database(f"sqlite:///{tmp_path / 'idle.db'}")
    db.migrate()
    sid, _ = store.create_session(db, "depth", {}, "idle", max_sessions=10, token_ttl_s=None)
    queries: Counter[str] = Counter()
    poll_events, get_session = events._poll_events, store.get_session
    monkeypatch.setattr(events, "_poll_events", lambda *a: (queries.update(["events"]), poll_events(*a))[1])
    monkeypatch.setattr(store, "get_session", lambda *a: (queries.update(["session"]), get_session(*a))[1])

    def commit_a_result() -> None:  # what the worker's commit changes in the session's row: one failed frame
        with db.session() as s:
            s.execute(update(SessionRow).where(SessionRow.id == sid).values(errors=SessionRow.errors + 1))

    async def scenario() -> tuple[Counter[str], Counter[str], Counter[str], list[list[bytes]]]:
        notifier = EventNotifier(db, poll_s=events.EVENT_POLL_S, max_per_session=16, max_per_client=32)
        received: list[list[bytes]] = [[] for _ in range(4)]

        async def consume(out: list[bytes]) -> None:
            sub = notifier.subscribe(sid, "127.0.0.1")
            async for event in events.event_stream(db, sid, _OpenRequest(), -1, 0.0, map_after=-1,  # type: ignore[arg-type]
                                                   sub=sub):  # fmt: skip
                out.append(event)

        tasks = [asyncio.create_task(consume(out)) for out in received]
        await asyncio.sleep(4.5)
        idle = Counter(queries)
        await asyncio.to_thread(commit_a_result)
        await asyncio.sleep(1.0)
        woken = Counter(queries)
        await asyncio.to_thread(store.delete_session, db, sid)
        await asyncio.wait_for(asyncio.gather(*tasks), 10.0)
        return idle, woken, Counter(queries), received

    idle, woken, ended, received = asyncio.run(scenario())
    assert idle["events"] <= 2 * 4 and idle["session"] == 0, idle
    assert woken["events"] - idle["events"] == 4 and woken["session"] == 0, (idle, woken)
    assert all(out[0].startswith(b"event: status") and out[-1].startswith(b"event: deleted") for out in received)
    assert ended["session"] == 4, ended


def test_a_burst_of_requests_reads_each_session_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """200 requests at once over 10 sessions not in the cache (the attack's 200 streams, opened together): each
    session read once, the other requests waiting for that read; all authorized, a wrong token still refused.
    Before: each of the 200 read its session through the thread pool (none was cached yet when it looked)."""
    db = Database(f"sqlite:///{tmp_path / 'burst.db'}")
    db.migrate()
    sessions = [store.create_session(db, "depth", {}, f"s{k}", max_sessions=20, token_ttl_s=None) for k in range(10)]
    reads: Counter[str] = Counter()
    get_session = store.get_session
    monkeypatch.setattr(store, "get_session", lambda d, sid: (reads.update([sid]), get_session(d, sid))[1])
    access = Access(db, None, Limits())

    def request(token: str) -> Request:
        return Request({"type": "http", "method": "GET", "path": "/", "headers": [(b"authorization",
                        f"Bearer {token}".encode())]})  # fmt: skip

    async def burst() -> list[Any]:
        calls = [access.authorize(request(sessions[k % 10][1]), sessions[k % 10][0]) for k in range(200)]
        calls.append(access.authorize(request("not-the-token"), sessions[0][0]))
        return await asyncio.gather(*calls, return_exceptions=True)

    answers = asyncio.run(burst())
    refused = [a for a in answers[:200] if not isinstance(a, store.SessionInfo)]
    assert not refused, refused[:3]
    assert isinstance(answers[200], UploadError) and answers[200].status == 403, answers[200]
    assert reads == Counter({sid: 1 for sid, _ in sessions}), reads


def _first_events_of_32_streams(db: Database, sids: list[str]) -> list[bytes]:
    """32 event streams opened at once over the 4 sessions ``sids`` (stream k on ``sids[k % 4]``): each one's first
    event."""

    async def scenario() -> list[bytes]:
        notifier = EventNotifier(db, poll_s=events.EVENT_POLL_S, max_per_session=16, max_per_client=32)

        async def first_event(sid: str) -> bytes:
            stream = events.event_stream(db, sid, _OpenRequest(), -1, 0.0, map_after=-1,  # type: ignore[arg-type]
                                         sub=notifier.subscribe(sid, "127.0.0.1"))  # fmt: skip
            try:
                return await anext(stream)
            finally:
                await stream.aclose()

        return await asyncio.wait_for(asyncio.gather(*(first_event(sids[k % 4]) for k in range(32))), 30.0)

    return asyncio.run(scenario())


def test_a_burst_of_streams_reads_the_database_two_threads_at_a_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """32 streams opened at once (the attack's admitted ones) over 4 sessions: their first status and polls run at
    most ``STREAM_QUERY_THREADS`` (2) at a time, each stream still gets its status. Before: each read took a thread
    of the pool, 32 at once, and the frame writer's commits (another client's uploads) waited for the GIL behind
    them (commit p95 174-558 ms against 50-144 two at a time, measured)."""
    db = Database(f"sqlite:///{tmp_path / 'wide.db'}")
    db.migrate()
    sids = [store.create_session(db, "depth", {}, f"w{k}", max_sessions=10, token_ttl_s=None)[0] for k in range(4)]
    running, widest = 0, 0
    lock = threading.Lock()
    status = store.session_status

    def tracked(*args: Any) -> Any:
        nonlocal running, widest
        with lock:
            running += 1
            widest = max(widest, running)
        try:
            time.sleep(0.02)  # a read's time, so that reads started together overlap
            return status(*args)
        finally:
            with lock:
                running -= 1

    monkeypatch.setattr(store, "session_status", tracked)

    firsts = _first_events_of_32_streams(db, sids)
    assert all(event.startswith(b"event: status") for event in firsts), firsts[:2]
    assert widest <= 2, f"{widest} reads at once"


def test_a_client_at_its_stream_cap_is_refused_before_the_app(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A client with all its streams open asks for one more: ``429`` from its own count, before the app routes the
    request, checks its token or reads its session (the attack's 168 refused streams each went through the whole
    FastAPI stack and the session lookup). Before: the session was read and the token checked first (an unknown
    token: 401). Another client still opens its stream."""
    from lidarslam.service.app import create_app
    from lidarslam.service.settings import Settings

    notifiers: list[EventNotifier] = []  # the app's, as it makes it
    init = EventNotifier.__init__

    def capturing_init(self: EventNotifier, *args: Any, **kwargs: Any) -> None:
        notifiers.append(self)
        init(self, *args, **kwargs)

    monkeypatch.setattr(EventNotifier, "__init__", capturing_init)
    app = create_app(Settings(db_url=f"sqlite:///{tmp_path / 'cap.db'}"))
    sid, token = store.create_session(app.state.db, "lidar2d", {}, "cap", max_sessions=10, token_ttl_s=None)
    reads: Counter[str] = Counter()
    get_session = store.get_session
    monkeypatch.setattr(store, "get_session", lambda d, s: (reads.update([s]), get_session(d, s))[1])
    limit = Limits().max_streams_per_client
    notifiers[0]._by_client["127.0.0.1"] = limit  # its streams, all open
    path = f"/api/v1/sessions/{sid}/events"

    async def ask(address: str, headers: dict[str, str], query: str = "") -> httpx.Response:
        transport = httpx.ASGITransport(app=app, client=(address, 40000))
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            return await client.get(path + query, headers=headers)

    async def scenario() -> tuple[httpx.Response, httpx.Response, int, httpx.Response]:
        at_cap, no_token = await ask("127.0.0.1", auth(token)), await ask("127.0.0.1", {})
        refused_reads = reads[sid]
        return at_cap, no_token, refused_reads, await ask("127.0.0.2", auth(token), "?follow=false")

    at_cap, no_token, refused_reads, other = asyncio.run(scenario())
    assert at_cap.status_code == 429 and at_cap.json()["error"] == (
        f"127.0.0.1 has {limit} event streams open, the limit; close one"), at_cap.text  # fmt: skip
    assert at_cap.headers["retry-after"] == "1"
    assert no_token.status_code == 429, no_token.text
    assert refused_reads == 0, "the session was read for a request refused from the client's own count"
    assert other.status_code == 200 and other.text.startswith("event: status"), other.text[:200]


def test_streams_that_start_together_share_one_status_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """32 streams opened at once over 4 sessions (the attack's admitted ones): one status read a session, shared by
    the streams that asked while it was in flight; each stream still gets its own session's status first. Before:
    32 reads, seven queries each."""
    db = Database(f"sqlite:///{tmp_path / 'shared.db'}")
    db.migrate()
    sids = [store.create_session(db, "depth", {}, f"s{k}", max_sessions=10, token_ttl_s=None)[0] for k in range(4)]
    reads: Counter[str] = Counter()
    status = store.session_status
    monkeypatch.setattr(store, "session_status", lambda d, s: (reads.update([s]), status(d, s))[1])

    firsts = _first_events_of_32_streams(db, sids)
    for k, event in enumerate(firsts):
        assert event.startswith(b"event: status") and sids[k % 4].encode() in event, event[:200]
    assert reads == Counter({sid: 1 for sid in sids}), reads


def test_the_notifiers_first_poll_does_not_query_again_for_streams_that_saw_the_session_as_it_is(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Eight streams of a session where nothing happens: each queries its events once (the version it read before
    them handed to the notifier), and the notifier's first poll of the session, finding that version, wakes none.
    Before: that first poll woke every stream for a second query (16 for 8 streams; beside the attack's 32
    admitted streams, 32 more reads in the burst). A result committed afterwards still wakes each once."""
    db = Database(f"sqlite:///{tmp_path / 'first.db'}")
    db.migrate()
    sid, _ = store.create_session(db, "depth", {}, "first", max_sessions=10, token_ttl_s=None)
    queries: Counter[str] = Counter()
    poll_events = events._poll_events
    monkeypatch.setattr(events, "_poll_events", lambda *a: (queries.update([a[1]]), poll_events(*a))[1])

    def commit_a_result() -> None:
        with db.session() as s:
            s.execute(update(SessionRow).where(SessionRow.id == sid).values(errors=SessionRow.errors + 1))

    async def scenario() -> tuple[int, int, int]:
        notifier = EventNotifier(db, poll_s=events.EVENT_POLL_S, max_per_session=16, max_per_client=32)

        async def consume() -> None:
            stream = events.event_stream(db, sid, _OpenRequest(), -1, 0.0, map_after=-1,  # type: ignore[arg-type]
                                         sub=notifier.subscribe(sid, "127.0.0.1"))  # fmt: skip
            async for _event in stream:
                pass

        tasks = [asyncio.create_task(consume()) for _ in range(8)]
        await asyncio.sleep(1.5)
        idle, polls = queries[sid], notifier.polls
        await asyncio.to_thread(commit_a_result)
        await asyncio.sleep(1.0)
        woken = queries[sid]
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        return idle, polls, woken

    idle, polls, woken = asyncio.run(scenario())
    assert polls >= 10, polls  # the notifier did poll the session meanwhile
    assert idle == 8, f"{idle} event queries by 8 streams of an idle session"
    assert woken - idle == 8, (idle, woken)
