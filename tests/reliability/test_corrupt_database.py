"""A corrupt SQLite database (issue 14, item 8): a garbage header made the server run and answer every call 503
"retry later" for ever; corrupt pages mid-file left ``/readyz`` ready while every API call answered 503; a
zero-byte file became a fresh empty database, earlier sessions silently gone. Now ``lidarslam serve`` refuses to
start with "database is corrupt: PATH" (exit 1), and corruption met later is a 500, never a transient 503.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from reliability_helpers import PYTHON, PgCluster, free_port, pg_cluster, sim_scans, store_session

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


# ---------------------------------------------------------------- PostgreSQL


@pytest.fixture(scope="module")
def pg() -> Iterator[PgCluster]:
    with pg_cluster() as cluster:
        if cluster is None:
            pytest.skip("PostgreSQL is not installed")
        yield cluster


def corrupt_relation(pg: PgCluster, db_url: str, relation: str) -> None:
    """Overwrite pages of ``relation`` on disk (the cluster stopped, so nothing is cached), as a failing disk
    would: four pages mid-file, or the last page of a small one."""
    import psycopg

    dbname = db_url.rsplit("/", 1)[1]
    with psycopg.connect(f"host=127.0.0.1 port={pg.port} user=postgres dbname={dbname}", autocommit=True) as c:
        c.execute("CHECKPOINT")
        rel = c.execute("SELECT pg_relation_filepath(%s)", (relation,)).fetchone()[0]  # type: ignore[index]
    pg.stop()
    try:
        path = pg.data / rel
        data = bytearray(path.read_bytes())
        page, pages = 8192, len(data) // 8192
        for p in range(max(1, pages // 2), min(pages, max(1, pages // 2) + 4)):
            data[p * page : (p + 1) * page] = bytes([0xA5]) * page
        path.write_bytes(bytes(data))
    finally:
        pg.start()


def count_rows(pg: PgCluster, db_url: str, table: str) -> int:
    import psycopg

    dbname = db_url.rsplit("/", 1)[1]
    with psycopg.connect(f"host=127.0.0.1 port={pg.port} user=postgres dbname={dbname}", autocommit=True) as c:
        return int(c.execute(f"SELECT count(*) FROM {table}").fetchone()[0])  # type: ignore[index]


@pytest.mark.parametrize(("relation", "amcheck"), [("frames", False), ("uq_frames_session_seq", True)])
def test_serve_and_worker_refuse_a_corrupt_postgres_database(
    pg: PgCluster, tmp_path: Path, relation: str, amcheck: bool
) -> None:
    """Damaged heap pages of ``frames``, or (with the amcheck extension) of its unique index: ``serve`` (and
    ``worker``) exit 1 with "database is corrupt: URL (table ..., the error)" before serving, and change nothing.
    Before, PostgreSQL was not checked at start (SQLite only): both ran on the damaged database."""
    url = pg.fresh_database(f"corrupt_{relation}")
    sensor, scans = sim_scans(60)
    store_session(url, scans, sensor)
    if amcheck:
        import psycopg

        with psycopg.connect(f"host=127.0.0.1 port={pg.port} user=postgres dbname=corrupt_{relation}",
                             autocommit=True) as c:  # fmt: skip
            c.execute("CREATE EXTENSION amcheck")
    corrupt_relation(pg, url, relation)
    sessions_before = count_rows(pg, url, "sessions")
    commands = [["serve", "--port", str(free_port()), "--no-worker", "--admin-token", "x" * 24], ["worker"]]
    for command in commands[: 1 if amcheck else 2]:  # the worker's check is the same code: once is enough
        try:
            done = subprocess.run([PYTHON, "-m", "lidarslam.cli.main", *command, "--db", url], capture_output=True,
                                  text=True, timeout=60, cwd=tmp_path)  # fmt: skip
        except subprocess.TimeoutExpired as err:  # before: it served the damaged database
            pytest.fail(f"{command[0]} ran on a PostgreSQL database with damaged {relation} pages: {err}")
        out = done.stdout + done.stderr
        assert done.returncode == 1, out[-2000:]
        assert f"database is corrupt: {url} (table frames" in out and "Traceback" not in out, out[-2000:]
        assert ("its index uq_frames_session_seq" in out) == amcheck, out[-2000:]
    assert count_rows(pg, url, "sessions") == sessions_before == 1  # nothing changed, nothing lost


def test_postgres_corruption_errors_are_not_an_outage() -> None:
    """PostgreSQL's data_corrupted / index_corrupted (SQLSTATE XX001 / XX002) are corruption, a refused connection
    is not."""

    class PgError(Exception):
        def __init__(self, msg: str, sqlstate: str | None) -> None:
            super().__init__(msg)
            self.sqlstate = sqlstate

    assert is_corruption(PgError("invalid page in block 6 of relation base/16384/16399", "XX001"))
    assert is_corruption(PgError("index \"uq\" contains unexpected zero page at block 1", "XX002"))
    assert is_corruption(PgError("missing chunk number 0 for toast value 16420 in pg_toast_16390", "XX000"))
    assert not is_corruption(PgError("connection refused", "08006"))
