"""Group commit of uploads: one writer thread stores every queued frame in ONE transaction, then acknowledges them.

SQLite has one writer and every durable commit waits for an fsync; committing each upload alone caps the rate
at a few hundred per second and makes latency jump when the worker writes a checkpoint. The writer takes all
frames queued while the previous commit ran (up to ``max_batch``), inserts them with ``ON CONFLICT DO NOTHING``
on (session_id, seq), and resolves each upload only after the commit: an acknowledgement still always means
"committed", a re-sent frame gets the same acknowledgement, other content under a used seq is refused (409).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from lidarslam.service.codec import UploadError
from lidarslam.service.db import Database
from lidarslam.service.models import FrameRow, SessionRow


@dataclass(frozen=True)
class Ack:
    """What an upload is answered with; a re-sent frame gets the same body."""

    id: str
    seq: int
    sha256: str
    duplicate: bool

    def body(self) -> dict[str, Any]:
        return {"id": self.id, "seq": self.seq, "sha256": self.sha256, "stored": True}


@dataclass
class PendingFrame:
    sid: str
    seq: int
    stamp: float
    encoding: str
    payload: bytes
    sha256: str
    result: Ack | BaseException | None = None
    done: threading.Event = field(default_factory=threading.Event)
    loop: asyncio.AbstractEventLoop | None = None
    future: asyncio.Future[Ack] | None = None


def commit_frames(db: Database, batch: list[PendingFrame]) -> None:
    """Store a batch in one transaction; sets each item's result (Ack or UploadError) only if the commit succeeds.

    One multi-row INSERT for the batch (a statement per frame cost more than SQLite's own work on a 150 KB depth
    frame): the first item of each (session, seq) is inserted unless that seq is stored already; every other item
    is then judged against what is stored under its seq, committed before or in this very batch."""
    results: dict[int, Ack | BaseException] = {}
    with db.session() as s:
        sids = {item.sid for item in batch}
        alive = set(s.scalars(select(SessionRow.id).where(SessionRow.id.in_(sids))))
        first: dict[tuple[str, int], int] = {}  # (session, seq) -> index of its first item in the batch
        for k, item in enumerate(batch):
            if item.sid in alive:
                first.setdefault((item.sid, item.seq), k)
            else:
                results[k] = UploadError(f"session {item.sid} does not exist (deleted?)", 404, "id")
        inserted = _insert(s, db.dialect, [batch[k] for k in first.values()])
        stored = {key: batch[first[key]].sha256 for key in inserted}
        stored.update(_stored_sha256(s, [key for key in first if key not in inserted]))
        added: Counter[str] = Counter()
        for k, item in enumerate(batch):
            if k in results:
                continue
            key = (item.sid, item.seq)
            if first[key] == k and key in inserted:
                results[k] = Ack(item.sid, item.seq, item.sha256, duplicate=False)
                added[item.sid] += 1
            elif stored.get(key) == item.sha256:
                results[k] = Ack(item.sid, item.seq, item.sha256, duplicate=True)
            else:
                results[k] = UploadError(
                    f"seq {item.seq} was already stored with different content (sha256 {str(stored.get(key))[:12]}…);"
                    " sequence numbers must be unique within a session",
                    409,
                    "seq",
                )
        now = time.time()
        for sid, n in added.items():
            s.execute(
                update(SessionRow)
                .where(SessionRow.id == sid)
                .values(frames_received=SessionRow.frames_received + n, updated_at=now)
                # no SessionRow is loaded in this session, so nothing to synchronise: evaluating it cost 0.3-0.7 ms
                # of the writer's 2-3.6 ms of CPU a one-frame commit, GIL held
                .execution_options(synchronize_session=False)
            )
    for k, item in enumerate(batch):  # committed: now, and only now, the answers exist
        item.result = results[k]


def _insert(s: Session, dialect: str, items: list[PendingFrame]) -> set[tuple[str, int]]:
    """Insert the items (distinct (session, seq) each) in one statement; the keys of those not stored before."""
    if not items:
        return set()
    now = time.time()
    rows = [{"session_id": item.sid, "seq": item.seq, "stamp": item.stamp, "encoding": item.encoding,
             "payload": item.payload, "sha256": item.sha256, "received_at": now} for item in items]  # fmt: skip
    maker = pg_insert if dialect == "postgresql" else sqlite_insert
    stmt = maker(FrameRow).on_conflict_do_nothing(index_elements=["session_id", "seq"])
    # RETURNING tells inserted from skipped on both dialects (rowcount is not reliable for ON CONFLICT); its
    # order is unspecified, hence the keys. Executed with many rows, SQLAlchemy sends them as multi-row INSERTs
    # ("insertmanyvalues") from one cached compilation.
    returned = s.execute(stmt.returning(FrameRow.session_id, FrameRow.seq), rows)
    return {(sid, int(seq)) for sid, seq in returned}


def _stored_sha256(s: Session, keys: list[tuple[str, int]]) -> dict[tuple[str, int], str]:
    """The sha256 stored under each (session, seq) of ``keys`` that is stored."""
    by_session: dict[str, list[int]] = {}
    for sid, seq in keys:
        by_session.setdefault(sid, []).append(seq)
    found: dict[tuple[str, int], str] = {}
    for sid, seqs in by_session.items():
        query = select(FrameRow.seq, FrameRow.sha256).where(FrameRow.session_id == sid, FrameRow.seq.in_(seqs))
        found.update({(sid, int(seq)): sha for seq, sha in s.execute(query)})
    return found


class FrameWriter:
    """The single writer thread of the API process; ``store`` (async) and ``store_sync`` queue a frame,
    ``submit_many`` a group of them that goes into one commit."""

    def __init__(self, db: Database, *, max_batch: int = 64) -> None:
        self.db = db
        self.max_batch = max_batch
        self._queue: queue.Queue[list[PendingFrame]] = queue.Queue()  # a group stays in one batch
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.batches = 0
        self.frames = 0

    def _ensure_thread(self) -> None:
        with self._lock:
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="frame-writer", daemon=True)
                self._thread.start()

    @staticmethod
    def pending(sid: str, seq: int, stamp: float, encoding: str, payload: bytes) -> PendingFrame:
        return PendingFrame(sid, seq, stamp, encoding, payload, hashlib.sha256(payload).hexdigest())

    async def store(self, sid: str, seq: int, stamp: float, encoding: str, payload: bytes) -> Ack:
        item = self.pending(sid, seq, stamp, encoding, payload)
        item.loop = asyncio.get_running_loop()
        item.future = item.loop.create_future()
        self._ensure_thread()
        self._queue.put([item])
        return await item.future

    def submit(self, sid: str, seq: int, stamp: float, encoding: str, payload: bytes) -> PendingFrame:
        """Queue a frame without waiting: its ``done`` event is set once it is committed (or refused, ``result``
        an exception), so a feeder can keep several frames in the writer's next batch."""
        item = self.pending(sid, seq, stamp, encoding, payload)
        self.submit_many([item])
        return item

    def submit_many(self, items: list[PendingFrame]) -> None:
        """Queue frames made by :meth:`pending` without waiting, to be committed together (a feeder's group:
        one transaction for many frames costs little more than for one); each item's ``done`` as in ``submit``."""
        if items:
            self._ensure_thread()
            self._queue.put(items)

    def store_sync(self, sid: str, seq: int, stamp: float, encoding: str, payload: bytes) -> Ack:
        item = self.submit(sid, seq, stamp, encoding, payload)
        item.done.wait()
        if isinstance(item.result, BaseException):
            raise item.result
        assert item.result is not None
        return item.result

    def _run(self) -> None:
        while True:
            batch = list(self._queue.get())
            while len(batch) < self.max_batch:
                try:
                    batch.extend(self._queue.get_nowait())
                except queue.Empty:
                    break
            try:
                commit_frames(self.db, batch)
                self.batches += 1
                self.frames += len(batch)
            except Exception as err:  # the database failed: nothing of this batch was stored, tell every upload
                for item in batch:
                    item.result = err
            for item in batch:
                self._resolve(item)

    @staticmethod
    def _resolve(item: PendingFrame) -> None:
        item.done.set()
        if item.future is None or item.loop is None:
            return
        future, result = item.future, item.result

        def settle() -> None:
            if future.done():
                return
            if isinstance(result, BaseException):
                future.set_exception(result)
            elif result is not None:
                future.set_result(result)

        with contextlib.suppress(RuntimeError):  # the event loop is gone (shutdown)
            item.loop.call_soon_threadsafe(settle)
