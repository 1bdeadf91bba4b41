"""One watcher of the database for every open event stream of a process: each stream waits on its own event and
queries only when its session changed, instead of every stream polling the database every 20 ms from the thread
pool (200 streams that never read made every other request wait seconds).

:class:`EventNotifier` polls, every ``poll_s``, one cheap row per watched session (its ``next_seq`` and
``updated_at``, which every committed result changes, and its checkpoint's seq) in ONE query, and wakes the streams
of the sessions that changed or are gone; a stream queries the database only when woken (an idle one not at all: a
deletion check every 2 s per stream was most of the thread pool's work beside 32 streams that never read). It also
caps the streams open at once per session and per client address; a client at its cap is refused by
:class:`StreamCapMiddleware` before the app (routing, the token, the session) sees the request. The streams of a
session that start together share one read of its status (:meth:`EventNotifier.status`).
"""

from __future__ import annotations

import asyncio
import functools
import logging
import re
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import anyio.to_thread
from anyio import CapacityLimiter
from sqlalchemy.exc import DBAPIError, OperationalError

from lidarslam.service import store
from lidarslam.service.db import Database
from lidarslam.service.security import ASGIApp, Receive, Scope, Send, send_json_error
from lidarslam.service.upload_checks import UploadError

log = logging.getLogger("lidarslam.service")
T = TypeVar("T")
STREAM_QUERY_THREADS = 2  # the event streams' database reads running at once, in all
_STALE = object()  # a session's version as streams saw it differently: the next poll wakes them all
_limiters: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, CapacityLimiter] = weakref.WeakKeyDictionary()


async def stream_query(func: Callable[..., T], *args: Any) -> T:
    """``func(*args)`` in the thread pool, at most :data:`STREAM_QUERY_THREADS` of the event streams' reads at once.

    A read holds the GIL for most of its time (SQLAlchemy builds and maps rows in Python), and the frame writer's
    commit takes the GIL back at every call into SQLite: 32 streams opened at once ran 32 reading threads, and the
    commits of another client's uploads waited behind them. Measured with 96 stream starts (a status and two polls
    each) beside a writer committing a scan every 10 ms, four runs: 32 wide, the commits' p50 58-145 ms, p95
    174-558 ms, 9-33 commits in the burst; 2 wide, p50 26-43 ms, p95 50-144 ms, 30-42 commits; the burst itself took
    as long either way (1.3-3.0 s against 1.3-2.7 s, on 2 cores at load 7-10)."""
    loop = asyncio.get_running_loop()
    limiter = _limiters.get(loop)
    if limiter is None:
        limiter = _limiters[loop] = CapacityLimiter(STREAM_QUERY_THREADS)
    return await anyio.to_thread.run_sync(functools.partial(func, *args), limiter=limiter)


@dataclass(eq=False)
class Subscription:
    """One open stream: ``changed`` is set when its session changed (or is gone: ``gone``)."""

    sid: str
    client: str
    notifier: EventNotifier
    changed: asyncio.Event = field(default_factory=asyncio.Event)
    gone: bool = False
    closed: bool = False

    def close(self) -> None:
        """Give the stream's place back (idempotent)."""
        if not self.closed:
            self.closed = True
            self.notifier._remove(self)


class EventNotifier:
    def __init__(self, db: Database, *, poll_s: float, max_per_session: int, max_per_client: int) -> None:
        self.db = db
        self.poll_s = poll_s
        self.max_per_session = max_per_session
        self.max_per_client = max_per_client
        self._by_session: dict[str, set[Subscription]] = {}
        self._by_client: dict[str, int] = {}
        self._versions: dict[str, Any] = {}
        self._task: asyncio.Task[None] | None = None
        self._statuses: dict[str, asyncio.Task[dict[str, Any] | None]] = {}  # the status reads in flight
        self.polls = 0

    async def status(self, sid: str) -> dict[str, Any] | None:
        """The session's status (:func:`store.session_status`) for a stream that starts: one read for every stream
        of ``sid`` that asks while it is in flight. 32 streams opened at once over 10 sessions read 10 statuses, not
        32 (seven queries each, 2-5 ms of CPU with the GIL held mostly, while another client's commits wait)."""
        loop = asyncio.get_running_loop()
        read = self._statuses.get(sid)
        if read is None or read.get_loop() is not loop:
            read = loop.create_task(stream_query(store.session_status, self.db, sid))
            self._statuses[sid] = read
            read.add_done_callback(lambda done: self._status_done(sid, done))
        return await asyncio.shield(read)  # a stream that goes away does not cancel the others' read

    def _status_done(self, sid: str, done: asyncio.Task[dict[str, Any] | None]) -> None:
        if self._statuses.get(sid) is done:
            del self._statuses[sid]
        if not done.cancelled():
            done.exception()  # retrieved: every stream that awaited it was told, or none is left to tell

    def client_refusal(self, client: str) -> str | None:
        """Why ``client`` may open no more streams (it has all its own open), or None."""
        if self._by_client.get(client, 0) >= self.max_per_client:
            return f"{client} has {self.max_per_client} event streams open, the limit; close one"
        return None

    def subscribe(self, sid: str, client: str) -> Subscription:
        """A place for one more stream of ``sid`` from ``client``; UploadError 429 when either has all theirs."""
        if len(self._by_session.get(sid, ())) >= self.max_per_session:
            raise UploadError(f"session {sid} has {self.max_per_session} event streams open, the limit; close one",
                              429)  # fmt: skip
        if (refusal := self.client_refusal(client)) is not None:
            raise UploadError(refusal, 429)
        sub = Subscription(sid, client, self)
        self._by_session.setdefault(sid, set()).add(sub)
        self._by_client[client] = self._by_client.get(client, 0) + 1
        loop = asyncio.get_running_loop()
        if self._task is None or self._task.done() or self._task.get_loop() is not loop:
            self._task = loop.create_task(self._run(), name="event-notifier")
        return sub

    def saw(self, sid: str, version: Any) -> None:
        """A stream of ``sid`` read its events after reading the session at ``version``. The notifier's first poll
        of a session woke every stream for a second query (a result committed between a stream's query and that
        poll would otherwise have waited for the next change); with the version the streams read, it wakes them
        only if the session changed since. Streams that read it at different versions are all woken."""
        if version is None or sid not in self._by_session:
            return
        known = self._versions.get(sid)
        if known is None:
            self._versions[sid] = version
        elif known != version:
            self._versions[sid] = _STALE

    def _remove(self, sub: Subscription) -> None:
        subs = self._by_session.get(sub.sid)
        if subs is not None:
            subs.discard(sub)
            if not subs:
                del self._by_session[sub.sid]
                self._versions.pop(sub.sid, None)
        left = self._by_client.get(sub.client, 0) - 1
        if left > 0:
            self._by_client[sub.client] = left
        else:
            self._by_client.pop(sub.client, None)

    async def _run(self) -> None:
        while self._by_session:
            sids = list(self._by_session)
            try:
                versions = await stream_query(store.session_versions, self.db, sids)
            except (OperationalError, DBAPIError) as err:
                log.debug("event notifier: database unavailable: %s", err)
                await asyncio.sleep(1.0)
                continue
            self.polls += 1
            for sid in sids:
                version = versions.get(sid)
                if version is not None and self._versions.get(sid) == version:
                    continue
                # Also on a session's first poll: its streams queried before it, and a result committed between
                # their query and this poll would otherwise wait for the next change (they do not poll by time).
                self._versions[sid] = version
                for sub in self._by_session.get(sid, ()):
                    sub.gone = version is None
                    sub.changed.set()
            await asyncio.sleep(self.poll_s)


EVENTS_PATH = re.compile(r"^/api/v1/sessions/[^/]+/events$")


class StreamCapMiddleware:
    """Refuses ``GET …/events`` from a client that has all its streams open (429, as :meth:`EventNotifier.subscribe`
    does) before the app sees the request: no routing, no token check, no session read. 200 streams opened at once
    by one address: 168 refused, each through the whole FastAPI stack before (about 0.5 ms of CPU each on the event
    loop, in a burst). The client's own count only: a session's cap is still told after its token is checked."""

    def __init__(self, app: ASGIApp, notifier: EventNotifier) -> None:
        self.app = app
        self.notifier = notifier

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "GET" and EVENTS_PATH.match(scope.get("path", "")):
            client = scope.get("client")
            refusal = self.notifier.client_refusal(client[0] if client else "unknown")
            if refusal is not None:
                await send_json_error(send, 429, refusal, {"Retry-After": "1"})
                return
        await self.app(scope, receive, send)
