"""The database: engine set-up (SQLite pragmas, PostgreSQL pool) and Alembic migrations run at start-up."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, inspect, text
from sqlalchemy.exc import ArgumentError, DBAPIError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from lidarslam.errors import ServiceError

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
_MIGRATE_LOCK_KEY = 0x6C6964617253  # "lidarS": PostgreSQL advisory lock serialising concurrent start-ups
_migrate_lock = threading.Lock()
NEWEST_TABLE = "map_updates"  # created by the newest migration: present means migrated


CORRUPTION_MARKERS = (
    # SQLite
    "file is not a database",
    "database disk image is malformed",
    "malformed database schema",
    # PostgreSQL: damaged heap, index or TOAST pages, or transaction status (most are SQLSTATE XX001 / XX002)
    "invalid page in block",
    "page verification failed",
    "could not read block",
    "missing chunk number",
    "unexpected chunk number",
    "unexpected zero page",
    "could not access status of transaction",
)
# PostgreSQL's SQLSTATEs data_corrupted and index_corrupted.
CORRUPTION_SQLSTATES = ("XX001", "XX002")


class CorruptDatabaseError(ServiceError):
    """The database file is damaged: not an outage to wait out (the server refuses to start, requests get 500)."""


def is_corruption(err: BaseException) -> bool:
    """True for the errors of a damaged database: SQLite's file, PostgreSQL's pages (SQLSTATE XX001/XX002, or
    any of CORRUPTION_MARKERS in the message)."""
    orig = getattr(err, "orig", None) or err
    if getattr(orig, "sqlstate", None) in CORRUPTION_SQLSTATES:
        return True
    text = str(orig).lower()
    return any(marker in text for marker in CORRUPTION_MARKERS)


class Database:
    """An engine plus a session factory; ``dialect`` is "sqlite" or "postgresql"."""

    def __init__(self, url: str, *, echo: bool = False, durable: bool = True) -> None:
        """``durable=False`` (the worker's connections): on SQLite, commits skip the fsync of the WAL; still atomic
        and consistent after any crash, and after a power cut the last results are simply recomputed from the
        frames, which the API commits durably."""
        self.url = url
        try:
            if url.startswith("sqlite"):
                self.engine: Engine = create_engine(
                    url,
                    echo=echo,
                    connect_args={"timeout": 30, "check_same_thread": False},
                    pool_size=8,
                    max_overflow=16,
                )
                event.listen(self.engine, "connect", _sqlite_pragmas if durable else _sqlite_pragmas_fast)
                event.listen(self.engine, "begin", _sqlite_begin_immediate)
                # Readers use plain (deferred) transactions so they never wait for the write lock.
                self.read_engine: Engine = create_engine(
                    url, connect_args={"timeout": 30, "check_same_thread": False}, pool_size=8, max_overflow=16
                )
                event.listen(self.read_engine, "connect", _sqlite_pragmas)
                event.listen(self.read_engine, "begin", _sqlite_begin_deferred)
            else:
                self.engine = create_engine(
                    url,
                    echo=echo,
                    pool_pre_ping=True,
                    pool_size=8,
                    max_overflow=16,
                    pool_timeout=10,
                    connect_args={"connect_timeout": 5},
                )
                self.read_engine = self.engine
        except (ArgumentError, ImportError, ValueError) as err:
            raise ServiceError(f"database URL {url!r} is not usable: {err}") from err
        self.dialect = self.engine.dialect.name
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)
        self.read_sessions = sessionmaker(self.read_engine, expire_on_commit=False)

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session in a transaction: committed on success, rolled back on any error."""
        with self.sessions() as s, s.begin():
            yield s

    @contextmanager
    def read(self) -> Iterator[Session]:
        """A read-only transaction (on SQLite it never takes the write lock)."""
        with self.read_sessions() as s, s.begin():
            yield s

    def ping(self) -> bool:
        """True when the database answers a trivial query."""
        try:
            with self.engine.connect() as conn:
                conn.execute(text("SELECT 1"))
            return True
        except (OperationalError, DBAPIError):
            return False

    def schema_ready(self) -> bool:
        try:
            with self.engine.connect() as conn:
                return bool(inspect(conn).has_table(NEWEST_TABLE))
        except (OperationalError, DBAPIError):
            return False

    def sqlite_path(self) -> Path | None:
        """The SQLite file (None for PostgreSQL or an in-memory database)."""
        name = self.engine.url.database
        if self.dialect != "sqlite" or not name or name == ":memory:" or name.startswith("file:"):
            return None
        return Path(name)

    def location(self) -> str:
        """Where the data is, for messages: the SQLite file, else the URL with its password masked."""
        path = self.sqlite_path()
        return str(path) if path is not None else self.safe_url()

    def check_integrity(self) -> None:
        """Refuse a damaged database before serving it (it only reads: nothing is changed or lost).

        SQLite: CorruptDatabaseError "database is corrupt: PATH (...)" for a file of 0 bytes (SQLite would take it
        for a new empty database: earlier sessions silently gone), a header that is not SQLite's, or pages that
        ``PRAGMA quick_check`` finds damaged. A missing file is a new database. PostgreSQL: see
        :func:`check_postgres_pages`."""
        if self.dialect == "postgresql":
            check_postgres_pages(self)
            return
        path = self.sqlite_path()
        if path is None or not path.exists():
            return
        if path.stat().st_size == 0:
            raise CorruptDatabaseError(f"database is corrupt: {path} (0 bytes; an empty file is not a lidarslam "
                                       "database: restore it from a backup, or remove it to start afresh)")  # fmt: skip
        try:
            with self.engine.connect() as conn:
                problems = [str(r[0]) for r in conn.exec_driver_sql("PRAGMA quick_check(5)").fetchall()]
        except (OperationalError, DBAPIError) as err:
            if is_corruption(err):
                raise CorruptDatabaseError(f"database is corrupt: {path} ({getattr(err, 'orig', err)})") from err
            raise
        if problems != ["ok"]:
            raise CorruptDatabaseError(f"database is corrupt: {path} (integrity check: {'; '.join(problems)})")

    def create_private(self) -> None:
        """Create a missing SQLite file readable by its owner only (0600; its -wal and -shm files take the same
        mode), with its header written at once: never a 0-byte file, which :meth:`check_integrity` refuses."""
        path = self.sqlite_path()
        if path is None or path.exists():
            return
        import sqlite3

        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
        except FileExistsError:
            return  # another process created it meanwhile
        except OSError as err:
            raise ServiceError(f"cannot create the database {path}: {err.strerror}") from err
        con = sqlite3.connect(path)
        try:
            con.execute("PRAGMA journal_mode=WAL")  # writes the header
        finally:
            con.close()

    def migrate(self, *, retries: int = 3) -> None:
        """Upgrade the schema to the newest Alembic revision (safe when several processes start at once)."""
        from alembic import command
        from alembic.config import Config

        self.create_private()
        cfg = Config()
        cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
        cfg.set_main_option("sqlalchemy.url", self.url.replace("%", "%%"))
        last: Exception | None = None
        for attempt in range(retries):
            try:
                with _migrate_lock, self.engine.connect() as conn:
                    if self.dialect == "postgresql":
                        conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": _MIGRATE_LOCK_KEY})
                        conn.commit()
                    try:
                        cfg.attributes["connection"] = conn
                        command.upgrade(cfg, "head")
                        conn.commit()
                    finally:
                        if self.dialect == "postgresql":
                            conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": _MIGRATE_LOCK_KEY})
                            conn.commit()
                return
            except (OperationalError, DBAPIError) as err:
                if is_corruption(err):
                    raise CorruptDatabaseError(f"database is corrupt: {self.sqlite_path() or self.safe_url()} "
                                               f"({getattr(err, 'orig', err)})") from err  # fmt: skip
                # Another process may have created the tables between our check and our DDL: retry.
                last = err
                time.sleep(0.2 * (attempt + 1))
        raise ServiceError(f"database migration failed on {self.safe_url()}: {last}")

    def safe_url(self) -> str:
        """The URL with any password masked, for messages."""
        return self.engine.url.render_as_string(hide_password=True)

    def dispose(self) -> None:
        self.engine.dispose()
        self.read_engine.dispose()


def check_postgres_pages(db: Database) -> None:
    """Read every page of the service's tables on PostgreSQL: each table's heap and TOAST by sequential scans (page
    headers, and checksums where the cluster has them), its B-tree indexes with ``amcheck``'s ``bt_index_check``
    where that extension is installed. CorruptDatabaseError "database is corrupt: URL (table: error)" on a damaged
    page; a database without the tables is a new one; a part that cannot be read otherwise (unreachable, not
    permitted) is left to the migration's own retries and errors."""
    from lidarslam.service.models import Base

    try:
        with db.engine.connect() as conn:
            present = set(inspect(conn).get_table_names())
            amcheck = conn.execute(text("SELECT 1 FROM pg_extension WHERE extname = 'amcheck'")).first() is not None
            conn.commit()
            for table in (t.name for t in Base.metadata.sorted_tables if t.name in present):
                for what, statement in _page_reads(conn, table, amcheck):
                    try:
                        with conn.begin():
                            for knob in ("indexscan", "indexonlyscan", "bitmapscan"):  # every heap page, in order
                                conn.execute(text(f"SET LOCAL enable_{knob} = off"))
                            conn.execute(text(statement))
                    except (OperationalError, DBAPIError) as err:
                        if is_corruption(err):
                            problem = str(getattr(err, "orig", err)).strip()
                            raise CorruptDatabaseError(f"database is corrupt: {db.safe_url()} ({what}: {problem})"
                                                       ) from err  # fmt: skip
                        if not db.ping():
                            return
    except (OperationalError, DBAPIError) as err:
        if is_corruption(err):
            raise CorruptDatabaseError(f"database is corrupt: {db.safe_url()} ({getattr(err, 'orig', err)})") from err


def _page_reads(conn: Any, table: str, amcheck: bool) -> list[tuple[str, str]]:
    """(what, statement) reading every page of ``table``: its heap, its TOAST table, its B-tree indexes."""
    reads = [(f"table {table}", f'SELECT count(*) FROM "{table}"')]
    with conn.begin():
        toast = conn.execute(
            text("SELECT reltoastrelid::regclass::text FROM pg_class WHERE oid = CAST(:t AS regclass) "
                 "AND reltoastrelid <> 0"), {"t": table}
        ).scalar()  # fmt: skip
        indexes = [] if not amcheck else conn.execute(
            text("SELECT i.indexrelid::regclass::text FROM pg_index i JOIN pg_class c ON c.oid = i.indexrelid "
                 "JOIN pg_am a ON a.oid = c.relam WHERE i.indrelid = CAST(:t AS regclass) AND a.amname = 'btree'"),
            {"t": table},
        ).scalars().all()  # fmt: skip
    if toast:
        reads.append((f"table {table}, its TOAST {toast}", f"SELECT count(*) FROM {toast}"))
    reads += [(f"table {table}, its index {i}", f"SELECT bt_index_check('{i}'::regclass)") for i in indexes]
    return reads


def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    # Let SQLAlchemy's "begin" event issue BEGIN itself (pysqlite's implicit BEGIN is deferred and racy).
    dbapi_conn.isolation_level = None
    cur = dbapi_conn.cursor()
    # WAL lets the worker write poses while the API writes frames; FULL sync: an acknowledged commit survives a crash.
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=FULL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.close()


def _sqlite_pragmas_fast(dbapi_conn: Any, record: Any) -> None:
    _sqlite_pragmas(dbapi_conn, record)
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.close()


def _sqlite_begin_immediate(conn: Any) -> None:
    # Writers take the write lock up front: no "database is locked" upgrade failure mid-transaction.
    conn.exec_driver_sql("BEGIN IMMEDIATE")


def _sqlite_begin_deferred(conn: Any) -> None:
    conn.exec_driver_sql("BEGIN")
