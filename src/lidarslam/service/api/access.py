"""Who may do what: a session's bearer token (or the admin's), and the per-client request rate limit.

Uploads arrive ~10 times a second per session: :class:`Access` remembers a session's token hash and parameters for
``SESSION_CACHE_S`` instead of reading them for every frame. Deleting or rotating through this process forgets them
at once; another API process sharing the database sees a revocation within ``SESSION_CACHE_S``.
"""

from __future__ import annotations

import asyncio
import hashlib
import re
import threading
import time

from fastapi import Request
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from lidarslam.service import store
from lidarslam.service.api.bodies import frame_body_limit
from lidarslam.service.codec import UploadError
from lidarslam.service.db import Database, is_corruption
from lidarslam.service.security import Admission, RateLimiter, Refusal, Scope, bearer_token, client_key, is_admin
from lidarslam.service.settings import Limits

SESSION_ID = re.compile(r"^[0-9a-f]{32}$")
SESSION_CACHE_S = 1.0
# The session routes that take a body (POST .../frames, .../skip, .../token): authorized before it is read.
SESSION_BODY_PATH = re.compile(r"^/api/v1/sessions/([^/]+)/([^/]+)$")


class TTLCache:
    """A small thread-safe map whose entries expire after ``ttl_s`` seconds."""

    def __init__(self, ttl_s: float, size: int = 4096) -> None:
        self.ttl_s = ttl_s
        self.size = size
        self._items: dict[str, tuple[float, store.SessionInfo]] = {}
        self._lock = threading.Lock()

    def get(self, key: str) -> store.SessionInfo | None:
        with self._lock:
            hit = self._items.get(key)
            if hit is None or time.monotonic() - hit[0] > self.ttl_s:
                return None
            return hit[1]

    def put(self, key: str, value: store.SessionInfo) -> None:
        with self._lock:
            if len(self._items) >= self.size:
                self._items.clear()
            self._items[key] = (time.monotonic(), value)

    def forget(self, key: str) -> None:
        with self._lock:
            self._items.pop(key, None)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


class Access:
    """Checks a request's bearer token against a session (or the admin token) and its client's request rate."""

    def __init__(self, db: Database, admin_token: str | None, limits: Limits) -> None:
        self.db = db
        self.limits = limits
        self.admin_sha = hashlib.sha256(admin_token.encode()).hexdigest() if admin_token else None
        self.requests = RateLimiter(limits.request_rate_per_s, limits.request_burst)
        self.sessions = TTLCache(SESSION_CACHE_S)
        self._lookups: dict[str, asyncio.Task[store.SessionInfo | None]] = {}  # the session reads in flight

    def limit_requests(self, request: Request) -> None:
        host = request.client.host if request.client else "unknown"
        wait = self.requests.allow(host)
        if wait > 0:
            raise UploadError(f"too many requests from {host}; retry in {wait:.2f} s", 429)

    def require_admin(self, request: Request) -> None:
        token = bearer_token(request.headers.get("authorization"))
        if self.admin_sha is None:
            raise UploadError("admin endpoints are disabled: start the server with --admin-token", 403)
        if token is None:
            raise StarletteHTTPException(
                401, "missing Authorization: Bearer ADMIN_TOKEN", {"WWW-Authenticate": "Bearer"}
            )
        if not is_admin(token, self.admin_sha):
            raise UploadError("the admin token is wrong", 403)

    async def authorize(self, request: Request, sid: str) -> store.SessionInfo:
        """The session, if the bearer token is its own (or the admin's); 401/403 otherwise (404 for the admin)."""
        if not SESSION_ID.match(sid):
            raise UploadError("session id must be 32 lowercase hex digits", 404, "id")
        token = bearer_token(request.headers.get("authorization"))
        if token is None:
            raise StarletteHTTPException(401, "missing Authorization: Bearer TOKEN", {"WWW-Authenticate": "Bearer"})
        info = await self.session_info(sid)
        admin = is_admin(token, self.admin_sha)
        if info is None:
            if admin:
                raise UploadError(f"session {sid} does not exist", 404, "id")
            # As a wrong token: without the admin token, whether a session exists is not told.
            raise UploadError("this token does not grant access to this session", 403)
        if admin:
            return info
        if info.revoked or not store.token_matches(token, info.token_sha256):
            raise UploadError("this token does not grant access to this session", 403)
        if info.token_expires_at is not None and time.time() > info.token_expires_at:
            raise UploadError("this session's token has expired", 403)
        return info

    async def session_info(self, sid: str) -> store.SessionInfo | None:
        """The session ``sid`` (None if it does not exist): from the cache, else read once for every request that
        asks meanwhile; a burst of 200 requests over 10 sessions whose entries had expired (200 event streams
        opened at once) read 10 rows, not 200 through the thread pool."""
        info = self.sessions.get(sid)
        if info is not None:
            return info
        loop = asyncio.get_running_loop()
        lookup = self._lookups.get(sid)
        if lookup is None or lookup.get_loop() is not loop:
            lookup = loop.create_task(self._read_session(sid))
            self._lookups[sid] = lookup
            lookup.add_done_callback(lambda done: self._lookup_done(sid, done))
        return await asyncio.shield(lookup)  # a request that goes away does not cancel the others' read

    async def _read_session(self, sid: str) -> store.SessionInfo | None:
        info = await run_in_threadpool(store.get_session, self.db, sid)
        if info is not None and self._lookups.get(sid) is asyncio.current_task():  # not forgotten meanwhile
            self.sessions.put(sid, info)
        return info

    def forget(self, sid: str | None = None) -> None:
        """After a session (None: every session) was deleted or its token rotated: its cached row and any read of
        it in flight are dropped, so the next request reads it again."""
        if sid is None:
            self.sessions.clear()
            self._lookups.clear()
        else:
            self.sessions.forget(sid)
            self._lookups.pop(sid, None)

    def _lookup_done(self, sid: str, done: asyncio.Task[store.SessionInfo | None]) -> None:
        if self._lookups.get(sid) is done:
            del self._lookups[sid]
        if not done.cancelled():
            done.exception()  # retrieved: every request that awaited it was told, or none is left to tell

    async def authorize_map(self, request: Request, map_sid: str) -> store.SessionInfo:
        """The session a new one is to be created in (``"map"``), if the request's bearer token may read its
        outputs: its own token or the admin's, as for downloading its map. Every refusal names the field ``map``;
        without the admin token an unknown session and another session's are the same 403."""
        if not SESSION_ID.match(map_sid):
            raise UploadError("map must be a session id (32 lowercase hex digits)", 422, "map")
        if bearer_token(request.headers.get("authorization")) is None:
            err = UploadError("a session in a map needs the map session's token (or the admin's): Authorization:"
                              " Bearer TOKEN", 401, "map")  # fmt: skip
            err.headers = {"WWW-Authenticate": "Bearer"}  # type: ignore[attr-defined]
            raise err
        try:
            return await self.authorize(request, map_sid)
        except UploadError as err:
            message = str(err).replace("this session", f"the map session {map_sid}")
            if err.status == 404:
                message = f"map session {map_sid} does not exist"
            raise UploadError(message, err.status, "map") from err

    async def admit(self, scope: Scope) -> str | Admission | Refusal:
        """Who a request's body is charged to, decided from its headers before any of the body is read
        (:class:`~lidarslam.service.security.BodyLimitMiddleware`): a session route's token and session are
        checked here, so a request without a valid token is refused without buffering a byte; so is a frame of a
        content type its session does not take (415), and one longer than the largest frame of its type (413)."""
        match = SESSION_BODY_PATH.match(scope.get("path", ""))
        if match is None:
            return client_key(scope)
        request = Request(scope)
        try:
            info = await self.authorize(request, match.group(1))
            if match.group(2) == "frames":
                limit = frame_body_limit(info.kind, request.headers.get("content-type", ""), self.limits)
                return Admission(f"session:{match.group(1)}", limit)
        except UploadError as err:
            return Refusal(err.status, str(err), field=err.field)
        except StarletteHTTPException as err:
            return Refusal(err.status_code, str(err.detail), dict(err.headers or {}))
        except (OperationalError, DBAPIError, PoolTimeoutError) as err:
            if is_corruption(err):
                return Refusal(500, f"database is corrupt: {self.db.location()}; nothing was stored")
            return Refusal(503, "database unavailable; nothing was stored, retry later", {"Retry-After": "2"})
        return f"session:{match.group(1)}"
