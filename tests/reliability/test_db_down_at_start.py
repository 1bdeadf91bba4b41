"""``lidarslam serve`` started while its database is down: the process starts, ``/healthz`` answers, ``/readyz``
says 503 (JSON, ``Retry-After``) until the database is there, then the schema is migrated and it is ready, without
a restart; the worker beside it waits the same way and maps the first upload."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import pytest
from reliability_helpers import (
    ADMIN,
    auth,
    binary_headers,
    lidar_session_body,
    pg_cluster,
    scan_binary,
    sim_scans,
    start_server,
)


def wait_ready(url: str, timeout_s: float = 30.0) -> float:
    """Seconds until /readyz says 200."""
    start = time.monotonic()
    while time.monotonic() - start < timeout_s:
        if httpx.get(f"{url}/readyz", timeout=5).status_code == 200:
            return time.monotonic() - start
        time.sleep(0.2)
    raise AssertionError(f"/readyz never became ready within {timeout_s} s")


def assert_not_ready(url: str) -> None:
    assert httpx.get(f"{url}/healthz", timeout=5).status_code == 200  # the process itself is up
    res = httpx.get(f"{url}/readyz", timeout=5)
    assert res.status_code == 503 and int(res.headers["retry-after"]) > 0
    assert res.json()["status"] == 503 and "database" in res.json()["error"]


def test_serve_starts_with_its_sqlite_folder_missing_and_becomes_ready(tmp_path: Path) -> None:
    folder = tmp_path / "not-yet"  # SQLite cannot open a file in a folder that does not exist: "database down"
    server = start_server(f"sqlite:///{folder / 'service.db'}", tmp_path, worker=True)
    try:
        time.sleep(1.0)
        assert_not_ready(server.url)
        assert server.proc.poll() is None
        folder.mkdir()  # the database comes up
        wait_ready(server.url)
        sensor, scans = sim_scans(3)
        created = httpx.post(f"{server.url}/api/v1/sessions", json=lidar_session_body(sensor), timeout=10).json()
        sid, token = created["id"], created["token"]
        for i, scan in enumerate(scans):
            res = httpx.post(f"{server.url}/api/v1/sessions/{sid}/frames", content=scan_binary(i, scan),
                             headers=binary_headers(token), timeout=10)  # fmt: skip
            assert res.status_code == 200, res.text
        deadline = time.monotonic() + 60
        while httpx.get(f"{server.url}/api/v1/sessions/{sid}", headers=auth(token)).json()["frames_processed"] < 3:
            assert time.monotonic() < deadline, "the worker never mapped the frames"
            time.sleep(0.2)
    finally:
        server.stop()


def test_serve_starts_with_postgresql_down_and_becomes_ready(tmp_path: Path) -> None:
    with pg_cluster() as pg:
        if pg is None:
            pytest.skip("PostgreSQL is not installed (initdb/pg_ctl not found)")
        url = pg.fresh_database("late")
        pg.stop("fast")
        server = start_server(url, tmp_path)
        try:
            assert_not_ready(server.url)
            listing = httpx.get(f"{server.url}/api/v1/sessions", headers=auth(ADMIN), timeout=10)
            assert listing.status_code == 503 and listing.json()["status"] == 503
            pg.start()
            wait_ready(server.url)
            listing = httpx.get(f"{server.url}/api/v1/sessions", headers=auth(ADMIN), timeout=10)
            assert listing.status_code == 200 and listing.json() == {"sessions": []}
        finally:
            server.stop()
