"""Request limits and authentication helpers: body size (ASGI middleware), token buckets, bearer tokens."""

from __future__ import annotations

import hashlib
import hmac
import json
import threading
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


async def send_json_error(send: Send, status: int, message: str, headers: dict[str, str] | None = None) -> None:
    body = json.dumps({"error": message, "status": status}).encode()
    raw = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    raw += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


class BodyLimitMiddleware:
    """Refuses request bodies beyond ``max_bytes`` with 413 before the app sees them (memory stays bounded), and
    header blocks beyond ``max_header_bytes`` with 431."""

    def __init__(
        self, app: ASGIApp, max_bytes: int, max_header_bytes: int = 16 * 1024, max_inflight_bytes: int | None = None
    ) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.max_header_bytes = max_header_bytes
        # All bodies held at once, across requests: N concurrent near-limit uploads must not hold N x max_bytes.
        self.max_inflight_bytes = max_inflight_bytes or 4 * max_bytes
        self.inflight = 0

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
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                size = int(declared)
            except ValueError:
                await send_json_error(send, 400, "Content-Length is not an integer")
                return
            if size > self.max_bytes:
                await send_json_error(send, 413, f"body of {size} bytes exceeds the limit of {self.max_bytes} bytes")
                return
        chunks: list[bytes] = []
        total = 0
        try:
            while True:
                message = await receive()
                if message["type"] == "http.disconnect":
                    return
                chunk = message.get("body", b"")
                total += len(chunk)
                self.inflight += len(chunk)
                if total > self.max_bytes:
                    await send_json_error(send, 413, f"body exceeds the limit of {self.max_bytes} bytes")
                    return
                if self.inflight > self.max_inflight_bytes:
                    await send_json_error(send, 503, "server busy receiving other uploads; retry", {"Retry-After": "1"})
                    return
                chunks.append(chunk)
                if not message.get("more_body", False):
                    break
            body = b"".join(chunks)
            del chunks
            await self._forward(scope, receive, send, body)
        finally:
            self.inflight -= total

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
