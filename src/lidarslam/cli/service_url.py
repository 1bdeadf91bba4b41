"""The service URL of ``replay`` and ``capture``: checked before anything is sent, and said out loud when
the service cannot be reached (the client retries quietly for half a minute otherwise)."""

from __future__ import annotations

from urllib.parse import urlsplit

import httpx
import typer

from lidarslam.errors import ServiceError


def check_service_url(url: str) -> str:
    """``url`` when it is an http(s) URL with a host (and a numeric port, if any), else a ServiceError at once
    (a client would otherwise retry a URL that can never work)."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        hint = f"; did you mean http://{url}?" if "://" not in url else ""
        raise ServiceError(f"--url {url}: not an http:// or https:// URL with a host{hint}")
    try:
        parts.port  # noqa: B018 - parsing the port is the check
    except ValueError as err:
        raise ServiceError(f"--url {url}: the port is not a number from 0 to 65535") from err
    return url


class ReportUnreachable(httpx.BaseTransport):
    """httpx's own transport, printing one line on stderr when the service cannot be reached; the client then
    retries quietly (exponential backoff). Said again after the service has answered in between."""

    def __init__(self, url: str, *, retries: int, backoff_s: float = 0.2) -> None:
        self.inner = httpx.HTTPTransport()
        self.url = url
        # ServiceClient.request's schedule: backoff_s, doubling, at most 10 s a wait
        self.retry_s = sum(min(backoff_s * 2**k, 10.0) for k in range(retries))
        self.retries = retries
        self.reported = False

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        try:
            response = self.inner.handle_request(request)
        except (httpx.ConnectError, httpx.ConnectTimeout) as err:
            if not self.reported:
                self.reported = True
                typer.echo(f"cannot reach {self.url}: {self._why(err)}; {self._next()}", err=True)
            raise
        self.reported = False
        return response

    @staticmethod
    def _why(err: Exception) -> str:
        if "refused" in str(err).lower():
            return "connection refused (is `lidarslam serve` running there?)"
        return str(err) or type(err).__name__

    def _next(self) -> str:
        if not self.retries:
            return "not retrying (--retries 0)"
        return f"retrying {self.retries} times over about {self.retry_s:.0f} s (--retries)"

    def close(self) -> None:
        self.inner.close()
