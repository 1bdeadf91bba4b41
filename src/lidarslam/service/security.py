"""Request limits and authentication helpers: body size (ASGI middleware), token buckets, bearer tokens."""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import threading
import time
from collections.abc import Awaitable, Callable, MutableMapping
from dataclasses import dataclass, field
from typing import Any

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]
CLOSE = {"Connection": "close"}  # a refused body is not read: the connection cannot carry another request


async def send_json_error(
    send: Send, status: int, message: str, headers: dict[str, str] | None = None, *, field: str | None = None
) -> None:
    error: dict[str, Any] = {"error": message, "status": status, **({"field": field} if field else {})}
    body = json.dumps(error, separators=(",", ":")).encode()
    raw = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    raw += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


@dataclass(frozen=True)
class Refusal:
    """A request refused from its headers alone, before any of its body is read (``field`` named in the error)."""

    status: int
    message: str
    headers: dict[str, str] = field(default_factory=dict)
    field: str | None = None


@dataclass(frozen=True)
class BodyLimit:
    """The most bytes a request's body may hold (``what``: "body", "JSON body"); ``field`` names it in a 413."""

    max_bytes: int
    what: str
    field: str | None = None
    why: str = ""

    def refusal(self, size: int | None) -> str:
        """The 413's message for a body declaring ``size`` bytes (None: one that grew past the limit)."""
        of = "" if size is None else f" of {size} bytes"
        return f"{self.what}{of} exceeds the limit of {self.max_bytes} bytes{self.why}"


def is_json(content_type: bytes) -> bool:
    """Whether a Content-Type header names JSON (``application/json``, ``application/*+json``; any parameters)."""
    media_type = content_type.split(b";")[0].strip().lower()
    structured = media_type.startswith(b"application/") and media_type.endswith(b"+json")
    return media_type == b"application/json" or structured


@dataclass(frozen=True)
class Admission:
    """Who a request's body is charged to (``key``: "session:<id>", "client:<address>") and, where its route knows
    the most a valid body can hold (a frame of its session's kind, as its Content-Type), that tighter ``limit``."""

    key: str
    limit: BodyLimit | None = None


# Who a request's body is charged to (a key, or an Admission), or a Refusal; decided from the headers only.
Admit = Callable[[Scope], Awaitable[str | Admission | Refusal]]


def client_key(scope: Scope) -> str:
    client = scope.get("client")
    return f"client:{client[0] if client else 'unknown'}"


class BodyLimitMiddleware:
    """Bounds the request bodies held in memory, before the app sees them:

    * a body beyond ``max_bytes`` is refused with 413 (from its Content-Length, or as soon as it grows past); a JSON
      body (``application/json``, ``application/*+json``) beyond ``max_json_bytes`` likewise, so that a JSON body
      too large to be a valid frame is never received (receiving 15 MB bodies in a loop slowed every request);
    * ``admit`` (authentication and the session, from the headers) runs before any byte of the body is read: a
      request without a valid token costs no buffer at all, a frame of a content type its session does not take
      is refused (415), and one longer than the largest frame of its type (an :class:`Admission`'s limit) 413;
    * the bodies held at once, across requests, are capped at ``max_inflight_bytes`` and each client (the key
      ``admit`` gives: a session, or an address) at ``max_client_bytes`` of them (503 + Retry-After beyond);
      a body declared small (``small_body_bytes``) may also use a reserve of ``max_bytes`` beyond the cap, so
      that big uploads, stalled or not, never block a 10 Hz stream of scans;
    * a body that stops arriving for ``body_idle_s``, or is not complete after ``body_timeout_s``, is answered
      408 and its connection closed: a stalled upload gives its share back;
    * header blocks beyond ``max_header_bytes`` are refused with 431.
    """

    def __init__(
        self,
        app: ASGIApp,
        max_bytes: int,
        max_header_bytes: int = 16 * 1024,
        max_inflight_bytes: int | None = None,
        *,
        max_client_bytes: int | None = None,
        small_body_bytes: int = 1024 * 1024,
        body_idle_s: float = 10.0,
        body_timeout_s: float = 60.0,
        admit: Admit | None = None,
        max_json_bytes: int | None = None,
        json_why: str = "",
    ) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.max_json_bytes = min(max_bytes, max_json_bytes or max_bytes)
        self.json_why = json_why
        self.max_header_bytes = max_header_bytes
        # All bodies held at once, across requests: N concurrent near-limit uploads must not hold N x max_bytes.
        self.max_inflight_bytes = max_inflight_bytes or 4 * max_bytes
        self.max_client_bytes = max_client_bytes or max_bytes
        self.small_body_bytes = small_body_bytes
        self.body_idle_s = body_idle_s
        self.body_timeout_s = body_timeout_s
        self.admit = admit
        self.inflight = 0
        self.by_client: dict[str, int] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            header_bytes = sum(len(k) + len(v) + 4 for k, v in scope.get("headers") or [])
            if header_bytes > self.max_header_bytes:
                await send_json_error(
                    send, 431, f"request headers of {header_bytes} bytes exceed the limit of {self.max_header_bytes}"
                )
                return
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        limit = self.body_limit(headers)
        declared = headers.get(b"content-length")
        size: int | None = None
        if declared is not None:
            try:
                size = int(declared)
            except ValueError:
                await send_json_error(send, 400, "Content-Length is not an integer", CLOSE)
                return
            if size > limit.max_bytes:
                await send_json_error(send, 413, limit.refusal(size), CLOSE, field=limit.field)
                return
        admitted = await self.admit(scope) if self.admit is not None else client_key(scope)
        if isinstance(admitted, Refusal):
            await send_json_error(send, admitted.status, admitted.message, {**admitted.headers, **CLOSE},
                                  field=admitted.field)  # fmt: skip
            return
        key = admitted.key if isinstance(admitted, Admission) else admitted
        if isinstance(admitted, Admission) and admitted.limit is not None:
            limit = admitted.limit if admitted.limit.max_bytes < limit.max_bytes else limit
            if size is not None and size > limit.max_bytes:
                await send_json_error(send, 413, limit.refusal(size), CLOSE, field=limit.field)
                return
        small = size is not None and size <= self.small_body_bytes
        body = await self._read(key, small, limit, receive, send)
        if body is not None:
            await self._forward(scope, receive, send, body)

    def body_limit(self, headers: dict[bytes, bytes]) -> BodyLimit:
        """The limit of a request's body, by its Content-Type."""
        if is_json(headers.get(b"content-type", b"")):
            why = f" ({self.json_why})" if self.json_why else ""
            return BodyLimit(self.max_json_bytes, "JSON body", "body", why)
        return BodyLimit(self.max_bytes, "body")

    async def _read(self, key: str, small: bool, limit: BodyLimit, receive: Receive, send: Send) -> bytes | None:
        """The whole body, charged to ``key`` while it is read; None when it was refused (answered) or the client
        went away."""
        cap = self.max_inflight_bytes + (self.max_bytes if small else 0)
        chunks: list[bytes] = []
        total = 0
        deadline = time.monotonic() + self.body_timeout_s
        try:
            while True:
                wait_s = min(self.body_idle_s, deadline - time.monotonic())
                try:
                    message = await asyncio.wait_for(receive(), timeout=max(wait_s, 0.0))
                except TimeoutError:
                    idle = wait_s >= self.body_idle_s
                    why = f"no body data for {self.body_idle_s:g} s" if idle else (
                        f"body not complete after {self.body_timeout_s:g} s")  # fmt: skip
                    await send_json_error(send, 408, f"{why} ({total} bytes received); send it again", CLOSE)
                    return None
                if message["type"] == "http.disconnect":
                    return None
                chunk = message.get("body", b"")
                total += len(chunk)
                self.inflight += len(chunk)
                self.by_client[key] = self.by_client.get(key, 0) + len(chunk)
                if total > limit.max_bytes:
                    await send_json_error(send, 413, limit.refusal(None), CLOSE, field=limit.field)
                    return None
                if self.by_client[key] > self.max_client_bytes:
                    await send_json_error(send, 503, "this client's other uploads are still being received; retry",
                                          {"Retry-After": "1", **CLOSE})  # fmt: skip
                    return None
                if self.inflight > cap:
                    await send_json_error(send, 503, "server busy receiving other uploads; retry",
                                          {"Retry-After": "1", **CLOSE})  # fmt: skip
                    return None
                chunks.append(chunk)
                if not message.get("more_body", False):
                    return b"".join(chunks)
        finally:
            self.inflight -= total
            left = self.by_client.get(key, 0) - total
            if left > 0:
                self.by_client[key] = left
            else:
                self.by_client.pop(key, None)

    async def _forward(self, scope: Scope, receive: Receive, send: Send, body: bytes) -> None:
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


class RateLimiter:
    """Token buckets keyed by a string (session id or client address): ``allow(key)`` -> seconds to wait or 0."""

    def __init__(self, rate_per_s: float, burst: int, max_keys: int = 100_000) -> None:
        self.rate = rate_per_s
        self.burst = float(burst)
        self.max_keys = max_keys
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def allow(self, key: str) -> float:
        now = time.monotonic()
        with self._lock:
            tokens, last = self._buckets.get(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - last) * self.rate)
            if tokens >= 1.0:
                self._buckets[key] = (tokens - 1.0, now)
                wait = 0.0
            else:
                self._buckets[key] = (tokens, now)
                wait = (1.0 - tokens) / self.rate
            if len(self._buckets) > self.max_keys:
                # Forget full buckets (idle clients); bounded memory under many addresses.
                for k in [k for k, (t, _) in self._buckets.items() if t >= self.burst - 1][: self.max_keys // 2]:
                    del self._buckets[k]
        return wait


def bearer_token(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer TOKEN`` header, or None."""
    if not authorization:
        return None
    scheme, _, token = authorization.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        return None
    return token.strip()


def is_admin(token: str | None, admin_sha256: str | None) -> bool:
    if token is None or admin_sha256 is None:
        return False
    return hmac.compare_digest(hashlib.sha256(token.encode()).hexdigest(), admin_sha256)
