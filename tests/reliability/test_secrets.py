"""Secrets (issue 14, item 9): the admin token was printed to stdout even when the operator supplied it; the
database URL (a PostgreSQL password with it) was on the worker's command line, which ``ps`` shows every user, even
when it came from ``LIDARSLAM_DB``; the SQLite file was created 0644. Against ``lidarslam serve`` processes.
"""

from __future__ import annotations

import os
import stat
import subprocess
import time
from pathlib import Path

import httpx
import psutil
import pytest
from reliability_helpers import PYTHON, free_port

from lidarslam.errors import ConfigError
from lidarslam.service.settings import Settings

TOKEN = "supplied-admin-token-4f9c2e"
PG_URL = "postgresql+psycopg://mapper:hunter2-db-password@127.0.0.1:1/lidarslam"


def serve(tmp: Path, env: dict[str, str], *args: str) -> tuple[subprocess.Popen[str], str]:
    port = free_port()
    out = tmp / f"serve-{port}.log"
    with out.open("w") as fh:
        proc = subprocess.Popen([PYTHON, "-m", "lidarslam.cli.main", "serve", "--port", str(port), *args],
                                stdout=fh, stderr=subprocess.STDOUT, text=True, cwd=tmp,
                                env={**os.environ, **env})  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return proc, f"http://127.0.0.1:{port}"
        except httpx.TransportError:
            time.sleep(0.1)
        assert proc.poll() is None, out.read_text()
    proc.kill()
    raise AssertionError(out.read_text())


def stop(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def output(tmp: Path) -> str:
    return "".join(p.read_text() for p in tmp.glob("serve-*.log"))


def test_a_supplied_admin_token_is_never_printed(tmp_path: Path) -> None:
    db = f"sqlite:///{tmp_path / 'a.db'}"
    for env, args in [({"LIDARSLAM_ADMIN_TOKEN": TOKEN}, ()), ({}, ("--admin-token", TOKEN))]:
        proc, url = serve(tmp_path, env, "--db", db, "--no-worker", *args)
        try:  # the token works, it is just not shown
            res = httpx.get(f"{url}/api/v1/sessions", headers={"Authorization": f"Bearer {TOKEN}"})
            assert res.status_code == 200, res.text[:200]
        finally:
            stop(proc)
    text = output(tmp_path)
    assert TOKEN not in text and "sessions: http://127.0.0.1:" in text, text


def test_a_generated_admin_token_is_printed(tmp_path: Path) -> None:
    proc, _ = serve(tmp_path, {"LIDARSLAM_ADMIN_TOKEN": ""}, "--db", f"sqlite:///{tmp_path / 'g.db'}", "--no-worker")
    stop(proc)
    assert "/#admin=" in output(tmp_path), output(tmp_path)


def test_the_admin_token_file_must_be_private(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    secret = tmp_path / "admin-token"
    secret.write_text(TOKEN + "\n")
    secret.chmod(0o644)
    monkeypatch.delenv("LIDARSLAM_ADMIN_TOKEN", raising=False)
    monkeypatch.setenv("LIDARSLAM_ADMIN_TOKEN_FILE", str(secret))
    with pytest.raises(ConfigError, match="readable by others"):
        Settings.from_env()
    secret.chmod(0o600)
    assert Settings.from_env().admin_token == TOKEN


def test_the_database_url_is_not_on_the_worker_command_line(tmp_path: Path) -> None:
    """PostgreSQL is not even running here (port 1): the server serves without it, the worker waits for it."""
    proc, _ = serve(tmp_path, {"LIDARSLAM_DB": PG_URL, "LIDARSLAM_ADMIN_TOKEN": TOKEN})
    try:
        deadline = time.monotonic() + 20
        workers: list[psutil.Process] = []
        while not workers and time.monotonic() < deadline:
            workers = [c for c in psutil.Process(proc.pid).children(recursive=True) if "worker" in c.cmdline()]
            time.sleep(0.2)
        assert workers, "serve started no worker"
        time.sleep(1.0)  # past the worker's re-exec with single-threaded numerics
        workers = [c for c in psutil.Process(proc.pid).children(recursive=True) if "worker" in c.cmdline()]
        for w in workers:
            assert "hunter2" not in " ".join(w.cmdline()), w.cmdline()
    finally:
        stop(proc)
    assert "hunter2" not in output(tmp_path)


def test_the_sqlite_file_is_created_private(tmp_path: Path) -> None:
    db = tmp_path / "private.db"
    proc, url = serve(tmp_path, {"LIDARSLAM_ADMIN_TOKEN": TOKEN}, "--db", f"sqlite:///{db}", "--no-worker")
    try:
        assert httpx.post(f"{url}/api/v1/sessions", json={"kind": "depth"}).status_code == 201
        files = [p for p in tmp_path.iterdir() if p.name.startswith("private.db")]
        modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in files}
    finally:
        stop(proc)
    assert modes.get("private.db") == 0o600 and all(m & 0o077 == 0 for m in modes.values()), modes
