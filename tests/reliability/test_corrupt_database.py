"""A corrupt SQLite database (issue 14, item 8): a garbage header made the server run and answer every call 503
"retry later" for ever; corrupt pages mid-file left ``/readyz`` ready while every API call answered 503; a
zero-byte file became a fresh empty database, earlier sessions silently gone. Now ``lidarslam serve`` refuses to
start with "database is corrupt: PATH" (exit 1), and corruption met later is a 500, never a transient 503.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
from reliability_helpers import PYTHON, free_port, sim_scans, store_session

from lidarslam.service.db import CorruptDatabaseError, Database, is_corruption


def make_database(path: Path) -> None:
    """A database holding one session of 60 scans (~60 pages), closed cleanly (WAL checkpointed)."""
    sensor, scans = sim_scans(60)
    store_session(f"sqlite:///{path}", scans, sensor)
    assert not Path(f"{path}-wal").exists() or Path(f"{path}-wal").stat().st_size == 0


def corrupt(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "garbage header":
        data[:100] = b"this is not a database file, just garbage " * 2 + b"." * 16
    elif how == "corrupt pages":
        page = 4096
        for p in range(len(data) // page // 2, len(data) // page // 2 + 4):  # four pages mid-file
            data[p * page : (p + 1) * page] = bytes([0xA5]) * page
    elif how == "zero bytes":
        data = bytearray()
    path.write_bytes(bytes(data))


def serve(db: Path, tmp: Path) -> subprocess.CompletedProcess[str]:
    cmd = [PYTHON, "-m", "lidarslam.cli.main", "serve", "--port", str(free_port()), "--db", f"sqlite:///{db}",
           "--no-worker", "--admin-token", "x" * 24]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=tmp)


@pytest.mark.parametrize("how", ["garbage header", "corrupt pages", "zero bytes"])
def test_serve_refuses_a_corrupt_database(tmp_path: Path, how: str) -> None:
    db = tmp_path / "sessions.db"
    make_database(db)
    corrupt(db, how)
    try:
        done = serve(db, tmp_path)
    except subprocess.TimeoutExpired as err:  # before: it served the damaged file (or an empty new one)
        pytest.fail(f"serve ran on a database with {how}: {err}")
    out = done.stdout + done.stderr
    assert done.returncode == 1, out[-2000:]
    assert f"database is corrupt: {db}" in out and "Traceback" not in out, out[-2000:]
    assert how != "zero bytes" or db.stat().st_size == 0  # nothing was created over it


def test_corruption_met_while_serving_is_not_an_outage(tmp_path: Path) -> None:
    """The errors a damaged file gives are told apart from an outage (500, not 503 + Retry-After)."""
    db = tmp_path / "later.db"
    make_database(db)
    corrupt(db, "corrupt pages")
    database = Database(f"sqlite:///{db}")
    try:
        with pytest.raises(CorruptDatabaseError, match="database is corrupt"):
            database.check_integrity()
        import sqlite3

        with pytest.raises(sqlite3.DatabaseError) as err:
            con = sqlite3.connect(db)
            con.execute("SELECT count(*), sum(length(payload)) FROM frames").fetchall()
        assert is_corruption(err.value)
    finally:
        database.dispose()
    assert not is_corruption(RuntimeError("connection refused"))
    assert os.path.exists(db)
