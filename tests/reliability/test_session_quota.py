"""One client taking the whole session quota (issue 14, item 6): anonymous ``POST /sessions`` in a loop made 10 000
sessions in ~4.5 min, then everyone got ``429 … Retry-After: 1`` for good (and ``replay`` retried it 8 times).
Now each client address holds at most ``max_sessions_per_client``, idle sessions expire when a quota is reached,
and a quota's 429 has no Retry-After (the client does not retry it).

Against a real server on loopback; a second client address is 127.0.0.2 (the loopback network).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from reliability_helpers import start_server

from lidarslam.errors import ServiceError
from lidarslam.service.client import ServiceClient

QUOTA = 20
IDLE_S = 3.0


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Any]:
    env = {"LIDARSLAM_MAX_SESSIONS_PER_CLIENT": str(QUOTA), "LIDARSLAM_SESSION_IDLE_S": str(IDLE_S)}
    srv = start_server(f"sqlite:///{tmp_path / 'quota.db'}", tmp_path, env=env)
    try:
        yield srv
    finally:
        srv.stop()


def test_one_client_cannot_take_every_session(server: Any) -> None:
    with httpx.Client(base_url=server.url, timeout=30) as http:
        created = [http.post("/api/v1/sessions", json={"kind": "depth"}) for _ in range(QUOTA)]
        t_full = time.monotonic()
        assert all(r.status_code == 201 for r in created), [r.text[:100] for r in created if r.status_code != 201]
        over = http.post("/api/v1/sessions", json={"kind": "depth"})
        assert over.status_code == 429 and over.json()["field"] == "sessions", over.text[:300]
        assert "retry-after" not in over.headers, over.headers
        # the project's client gives up at once on a quota (it retried 429 eight times)
        client = ServiceClient(server.url, retries=8)
        t0 = time.monotonic()
        with pytest.raises(ServiceError, match="429"):
            client.create_session("depth")
        assert client.retry_count == 0 and time.monotonic() - t0 < 2.0
        client.close()
    # another client address still creates sessions
    other = httpx.Client(base_url=server.url, timeout=30, transport=httpx.HTTPTransport(local_address="127.0.0.2"))
    with other:
        res = other.post("/api/v1/sessions", json={"kind": "depth"})
        assert res.status_code == 201, res.text[:300]
    # once the first client's sessions are idle for session_idle_s, they expire and it may create again
    time.sleep(max(0.0, IDLE_S + 0.5 - (time.monotonic() - t_full)))
    with httpx.Client(base_url=server.url, timeout=30) as http:
        again = http.post("/api/v1/sessions", json={"kind": "depth"})
        assert again.status_code == 201, again.text[:300]
        gone = http.get(f"/api/v1/sessions/{created[0].json()['id']}",
                        headers={"Authorization": f"Bearer {created[0].json()['token']}"})  # fmt: skip
        assert gone.status_code in (403, 404), gone.text[:200]
