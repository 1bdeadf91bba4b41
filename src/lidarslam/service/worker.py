"""The worker: claims sessions with pending frames under a lease and runs their pipelines.

Design (one transaction per processed frame, so a worker killed at any moment leaves nothing half-done):

1. **Claim** a session whose next frame (``frames.seq == sessions.next_seq``) is stored and whose lease has
   expired: on PostgreSQL ``SELECT ... FOR UPDATE OF leases SKIP LOCKED`` so concurrent workers never wait on
   each other, on SQLite the same SELECT inside ``BEGIN IMMEDIATE`` plus a conditional UPDATE.
2. **Restore** the pipeline: the in-memory copy if this worker processed the session last, else the checkpoint
   (the pickled pipeline after frame ``c``), then a deterministic replay of the stored frames ``c+1 .. next_seq-1``
   whose results are already committed.
3. **Process** frames in sequence order, only the next contiguous one; out-of-order uploads wait for the gap.
   Each result is committed in ONE transaction with: the lease renewal (fenced on ``owner``: a worker that lost its
   lease cannot commit), ``next_seq`` advanced by a conditional UPDATE, the pose row (unique on session+seq), and
   every ``checkpoint_every`` frames or ``checkpoint_interval_s`` seconds the checkpoint of the pipeline, and the
   live map's delta of the group (a ``map_updates`` row; a full refresh after a loop closure deletes the older ones).
4. When the session has no next frame, release the lease. The checkpoint of its last frame is written at once
   only when it is due by the rule of step 3 (or the session has none yet); else when the session stays idle for
   ``checkpoint_interval_s`` (a live 10 Hz session would otherwise write its whole state after every frame: MBs
   for a 3D map). Checkpoints are a shortcut only: a resumed session replays the committed frames after the last.
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import socket
import threading
import time
import traceback
import uuid
from collections import OrderedDict
from dataclasses import dataclass

from sqlalchemy import and_, delete, insert, select, update
from sqlalchemy.exc import DBAPIError, OperationalError

from lidarslam.errors import LidarSlamError, ServiceError
from lidarslam.service.db import Database
from lidarslam.service.live_map import MapDelta
from lidarslam.service.models import CheckpointRow, FrameRow, LeaseRow, MapUpdateRow, PoseRow, SessionRow
from lidarslam.service.pipelines import PipelineUnavailableError, SessionPipeline, new_pipeline, warm_up_pipelines
from lidarslam.service.settings import Settings

log = logging.getLogger("lidarslam.worker")
BATCH = 16
GROUP_S = 0.05
Result = tuple[int, float, "list[float] | None", "str | None"]


class LeaseLostError(Exception):
    """Another worker owns the session now (or it was deleted): drop the work in memory."""


@dataclass
class WorkerStats:
    frames: int = 0
    replayed: int = 0
    checkpoints: int = 0
    claims: int = 0
    lease_lost: int = 0
    db_errors: int = 0


class Worker:
    """Processes pending frames of any session; several workers (processes, machines) can share one database."""

    def __init__(
        self, db: Database, settings: Settings, *, owner: str | None = None, cache_size: int = 8
    ) -> None:
        self.db = db
        self.settings = settings
        self.owner = owner or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.stats = WorkerStats()
        self._cache: OrderedDict[str, tuple[int, SessionPipeline]] = OrderedDict()
        self._cache_size = cache_size
        # Per session: (monotonic time of its last checkpoint, what that checkpoint cost, s).
        self._ckpt_meta: dict[str, tuple[float, float]] = {}
        # Sessions whose newest processed frame has no checkpoint yet: sid -> (seq, monotonic time processed).
        self._unsaved: dict[str, tuple[int, float]] = {}

    # ---------------------------------------------------------------- loop
    def run(self, stop: threading.Event | None = None, *, until_idle: bool = False) -> None:
        """Work until ``stop`` is set (or, with ``until_idle``, until no session has a pending frame)."""
        stop = stop or threading.Event()
        backoff = self.settings.poll_s
        while not stop.is_set():
            try:
                done = self.step(stop)
                backoff = self.settings.poll_s
            except (OperationalError, DBAPIError) as err:
                # Database away (restart, network): keep nothing, retry with backoff.
                self.stats.db_errors += 1
                self._cache.clear()
                self._unsaved.clear()
                log.warning("database error, retrying in %.1f s: %s", backoff, err)
                stop.wait(backoff)
                backoff = min(backoff * 2, 5.0)
                continue
            if done == 0:
                self.flush_checkpoints(idle_s=0.0 if until_idle else self.settings.checkpoint_interval_s)
                if until_idle:
                    return
                stop.wait(self.settings.poll_s)
        try:
            self.flush_checkpoints(idle_s=0.0)
        except (OperationalError, DBAPIError) as err:
            log.warning("final checkpoints not written (the frames are replayed on resume): %s", err)

    def step(self, stop: threading.Event | None = None) -> int:
        """Claim one session and process its contiguous pending frames; returns how many were processed."""
        sid = self.claim()
        if sid is None:
            return 0
        self.stats.claims += 1
        try:
            return self.process(sid, stop)
        except PipelineUnavailableError as err:
            log.error("session %s: %s", sid, err)
            self.release(sid, backoff_s=30.0)  # leave its frames pending; retry later
            return 0
        except LeaseLostError:
            self.stats.lease_lost += 1
            self._cache.pop(sid, None)
            return 1

    # ---------------------------------------------------------------- lease
    def claim(self) -> str | None:
        now = time.time()
        pending = (
            select(LeaseRow.session_id)
            .join(SessionRow, SessionRow.id == LeaseRow.session_id)
            .join(FrameRow, and_(FrameRow.session_id == SessionRow.id, FrameRow.seq == SessionRow.next_seq))
            .where(LeaseRow.expires_at < now)
            .limit(1)
        )
        with self.db.read() as s:  # idle polls stay reads: on SQLite no write lock unless there is work
            if s.scalar(pending) is None:
                return None
        with self.db.session() as s:
            query = (
                select(LeaseRow.session_id)
                .join(SessionRow, SessionRow.id == LeaseRow.session_id)
                .join(
                    FrameRow, and_(FrameRow.session_id == SessionRow.id, FrameRow.seq == SessionRow.next_seq)
                )
                .where(LeaseRow.expires_at < now)
                .order_by(LeaseRow.expires_at)
                .limit(1)
            )
            if self.db.dialect == "postgresql":
                query = query.with_for_update(skip_locked=True, of=LeaseRow)
            sid = s.scalar(query)
            if sid is None:
                return None
            result = s.execute(
                update(LeaseRow)
                .where(LeaseRow.session_id == sid, LeaseRow.expires_at < now)
                .values(owner=self.owner, expires_at=now + self.settings.lease_s)
            )
            if result.rowcount != 1:  # type: ignore[attr-defined]
                return None
        return str(sid)

    def release(self, sid: str, backoff_s: float = 0.0) -> None:
        """Give the session back; ``backoff_s`` > 0 keeps every worker off it for that long."""
        expires = time.time() + backoff_s if backoff_s > 0 else time.time() - self.settings.lease_s
        with self.db.session() as s:
            s.execute(
                update(LeaseRow)
                .where(LeaseRow.session_id == sid, LeaseRow.owner == self.owner)
                .values(owner=None, expires_at=expires)
            )

    # ---------------------------------------------------------------- processing
    def process(self, sid: str, stop: threading.Event | None = None) -> int:
        with self.db.read() as s:
            row = s.get(SessionRow, sid)
            if row is None:
                raise LeaseLostError(sid)
            kind, params, next_seq = row.kind, json.loads(row.params_json), row.next_seq
            ckpt_seq = s.scalar(select(CheckpointRow.seq).where(CheckpointRow.session_id == sid))
        pipeline, ckpt_seq = self._restore(sid, kind, params, next_seq, ckpt_seq)
        last_ckpt_time, ckpt_cost_s = self._ckpt_meta.get(sid, (time.monotonic(), 0.0))
        unsaved = self._unsaved.pop(sid, None)
        processed = 0
        lease_deadline = time.monotonic() + self.settings.lease_s * 0.5
        while stop is None or not stop.is_set():
            frames = self._next_frames(sid, next_seq)
            if not frames:
                break
            group: list[Result] = []
            group_start = time.monotonic()
            for k, (seq, stamp, encoding, payload) in enumerate(frames):
                pose, error = self._run_frame(pipeline, seq, encoding, payload)
                group.append((seq, stamp, pose, error))
                # A backlog is committed in groups (one transaction per ~GROUP_S of work); a live frame alone.
                if k < len(frames) - 1 and time.monotonic() - group_start < GROUP_S:
                    continue
                elapsed = time.monotonic() - last_ckpt_time
                # Every N frames or T seconds, but never more than ~10 % of the time on checkpoints (a 3D map's
                # pickle grows to many MB): the frames after a checkpoint are replayed on resume anyway.
                due = elapsed >= 10 * ckpt_cost_s and (
                    seq - (ckpt_seq if ckpt_seq is not None else -1) >= self.settings.checkpoint_every
                    or elapsed >= self.settings.checkpoint_interval_s
                )
                t0 = time.monotonic()
                delta = pipeline.take_map_delta()  # before the pickle: nothing pending goes into a checkpoint
                state = pickle.dumps(pipeline, protocol=pickle.HIGHEST_PROTOCOL) if due else None
                self._commit_group(sid, group, state, delta)
                self._cache[sid] = (seq, pipeline)
                if state is not None:
                    ckpt_seq, last_ckpt_time = seq, time.monotonic()
                    ckpt_cost_s = last_ckpt_time - t0
                    self._ckpt_meta[sid] = (last_ckpt_time, ckpt_cost_s)
                    self.stats.checkpoints += 1
                next_seq = seq + 1
                processed += len(group)
                self.stats.frames += len(group)
                group = []
                group_start = time.monotonic()
            if time.monotonic() > lease_deadline:
                break  # let other sessions have their turn; the lease is renewed with every commit anyway
        if not processed and unsaved is not None:
            self._unsaved[sid] = unsaved
        if processed and ckpt_seq != next_seq - 1:
            if ckpt_seq is None:  # a first checkpoint at once: downloads need one
                self._checkpoint(sid, next_seq - 1, pipeline)
            else:
                self._unsaved[sid] = (next_seq - 1, time.monotonic())
        if sid in self._cache:
            self._cache.move_to_end(sid)
        while len(self._cache) > self._cache_size:
            old = next(iter(self._cache))
            if old in self._unsaved:
                self.flush_checkpoints(idle_s=0.0, only=old)
            self._cache.pop(old, None)
            self._unsaved.pop(old, None)
        self.release(sid)
        return processed

    def _checkpoint(self, sid: str, seq: int, pipeline: SessionPipeline) -> None:
        """The checkpoint after frame ``seq`` (the caller holds the lease)."""
        t0 = time.monotonic()
        self._commit_checkpoint(sid, seq, pickle.dumps(pipeline, protocol=pickle.HIGHEST_PROTOCOL))
        self._ckpt_meta[sid] = (time.monotonic(), time.monotonic() - t0)
        self._unsaved.pop(sid, None)
        self.stats.checkpoints += 1

    def flush_checkpoints(self, *, idle_s: float, only: str | None = None) -> int:
        """Checkpoint the sessions this worker processed last whose newest frame has none, once idle for
        ``idle_s``; skipped where another worker took the session since. Returns how many were written."""
        written = 0
        now = time.monotonic()
        for sid, (seq, at) in list(self._unsaved.items()):
            if (only is not None and sid != only) or now - at < idle_s:
                continue
            self._unsaved.pop(sid, None)
            cached = self._cache.get(sid)
            if cached is None or cached[0] != seq or not self._claim_session(sid):
                continue
            try:
                with self.db.read() as s:
                    still = s.scalar(select(SessionRow.next_seq).where(SessionRow.id == sid)) == seq + 1
                if still:
                    self._checkpoint(sid, seq, cached[1])
                    written += 1
            except LeaseLostError:
                pass
            finally:
                self.release(sid)
        return written

    def _claim_session(self, sid: str) -> bool:
        """The lease of this one session, if nobody holds it."""
        now = time.time()
        with self.db.session() as s:
            result = s.execute(
                update(LeaseRow)
                .where(LeaseRow.session_id == sid, LeaseRow.expires_at < now)
                .values(owner=self.owner, expires_at=now + self.settings.lease_s)
            )
        return bool(result.rowcount == 1)  # type: ignore[attr-defined]

    def _restore(
        self, sid: str, kind: str, params: dict[str, object], next_seq: int, ckpt_seq: int | None
    ) -> tuple[SessionPipeline, int | None]:
        cached = self._cache.get(sid)
        if cached is not None and cached[0] == next_seq - 1:
            return cached[1], ckpt_seq
        self._cache.pop(sid, None)
        start = -1
        pipeline: SessionPipeline | None = None
        if ckpt_seq is not None:
            with self.db.read() as s:
                ck = s.get(CheckpointRow, sid)
                if ck is not None:
                    try:
                        pipeline, start = pickle.loads(ck.state), ck.seq
                    except (
                        Exception
                    ) as err:  # written by another version of the code: rebuild from the frames
                        log.warning(
                            "session %s: checkpoint at seq %d unusable (%s); replaying from 0",
                            sid,
                            ck.seq,
                            err,
                        )
                        pipeline, start, ckpt_seq = None, -1, None
        if pipeline is None:
            pipeline = new_pipeline(kind, params)
        # Deterministic replay of the frames committed after the checkpoint.
        seq = start + 1
        while seq < next_seq:
            with self.db.read() as s:
                rows = s.execute(
                    select(FrameRow.seq, FrameRow.encoding, FrameRow.payload)
                    .where(FrameRow.session_id == sid, FrameRow.seq >= seq, FrameRow.seq < next_seq)
                    .order_by(FrameRow.seq)
                    .limit(BATCH)
                ).all()
            if not rows:
                break
            for r in rows:
                self._run_frame(pipeline, r.seq, r.encoding, r.payload)
                self.stats.replayed += 1
                seq = r.seq + 1
        pipeline.take_map_delta()  # the replayed frames' map updates were committed with their poses
        return pipeline, ckpt_seq

    def _next_frames(self, sid: str, next_seq: int) -> list[tuple[int, float, str, bytes]]:
        with self.db.read() as s:
            rows = s.execute(
                select(FrameRow.seq, FrameRow.stamp, FrameRow.encoding, FrameRow.payload)
                .where(FrameRow.session_id == sid, FrameRow.seq >= next_seq, FrameRow.seq < next_seq + BATCH)
                .order_by(FrameRow.seq)
            ).all()
        out: list[tuple[int, float, str, bytes]] = []
        for r in rows:  # only the contiguous run: an out-of-order frame waits for the gap to fill
            if r.seq != next_seq + len(out):
                break
            out.append((r.seq, r.stamp, r.encoding, r.payload))
        return out

    @staticmethod
    def _run_frame(
        pipeline: SessionPipeline, seq: int, encoding: str, payload: bytes
    ) -> tuple[list[float] | None, str | None]:
        try:
            _stamp, T = pipeline.add(encoding, payload, seq=seq)
            return [float(v) for v in T.reshape(-1)], None
        except LidarSlamError as err:
            return None, f"frame {seq}: {err}"
        except Exception as err:  # a pipeline bug must not stall the session: record it against the frame
            log.error("frame %d raised:\n%s", seq, traceback.format_exc())
            return None, f"frame {seq}: internal error {type(err).__name__}: {err}"

    def _fence(self, s: object, sid: str) -> None:
        from sqlalchemy.orm import Session

        assert isinstance(s, Session)
        renewed = s.execute(
            update(LeaseRow)
            .where(LeaseRow.session_id == sid, LeaseRow.owner == self.owner)
            .values(expires_at=time.time() + self.settings.lease_s)
        )
        if renewed.rowcount != 1:  # type: ignore[attr-defined]
            raise LeaseLostError(sid)

    def _commit(
        self,
        sid: str,
        seq: int,
        stamp: float,
        pose: list[float] | None,
        error: str | None,
        state: bytes | None,
    ) -> None:
        self._commit_group(sid, [(seq, stamp, pose, error)], state)

    def _commit_group(
        self, sid: str, group: list[Result], state: bytes | None, delta: MapDelta | None = None
    ) -> None:
        """Consecutive results (seq, stamp, pose, error), optionally the checkpoint after the last and the live
        map's delta over the group, atomically."""
        now = time.time()
        first, last = group[0][0], group[-1][0]
        with self.db.session() as s:
            self._fence(s, sid)
            values: dict[str, object] = {"next_seq": last + 1, "updated_at": now}
            posed = [r for r in group if r[2] is not None]
            if posed:
                seq, stamp, pose, _ = posed[-1]
                values["last_pose_json"] = json.dumps({"seq": seq, "stamp": stamp, "T": pose})
            failed = [r for r in group if r[3] is not None]
            if failed:
                values["errors"] = SessionRow.errors + len(failed)
                values["last_error"] = failed[-1][3]
            advanced = s.execute(
                update(SessionRow).where(SessionRow.id == sid, SessionRow.next_seq == first).values(**values)
            )
            if advanced.rowcount != 1:  # type: ignore[attr-defined]
                raise LeaseLostError(sid)
            rows = [
                {
                    "session_id": sid,
                    "seq": seq,
                    "stamp": stamp,
                    "pose_json": json.dumps(pose) if pose is not None else None,
                    "error": error,
                    "processed_at": now,
                    "worker": self.owner[:100],
                }
                for seq, stamp, pose, error in group
            ]
            s.execute(insert(PoseRow), rows)
            if delta is not None:
                if delta.full:  # it holds the whole map: older deltas are of no use to any client
                    s.execute(delete(MapUpdateRow).where(MapUpdateRow.session_id == sid))
                s.add(
                    MapUpdateRow(
                        session_id=sid,
                        seq=delta.seq,
                        first_seq=delta.first_seq,
                        full=delta.full,
                        payload=delta.to_json(),
                        created_at=now,
                    )
                )
            if state is not None:
                self._put_checkpoint(s, sid, last, state, now)

    def _commit_checkpoint(self, sid: str, seq: int, state: bytes) -> None:
        with self.db.session() as s:
            self._fence(s, sid)
            self._put_checkpoint(s, sid, seq, state, time.time())

    @staticmethod
    def _put_checkpoint(s: object, sid: str, seq: int, state: bytes, now: float) -> None:
        from sqlalchemy.orm import Session

        assert isinstance(s, Session)
        row = s.get(CheckpointRow, sid)
        if row is None:
            s.add(CheckpointRow(session_id=sid, seq=seq, state=state, created_at=now))
        else:
            row.seq, row.state, row.created_at = seq, state, now


def run_worker_forever(settings: Settings, stop: threading.Event | None = None) -> None:
    """Entry point of ``lidarslam worker``: migrate, then work until stopped."""
    db = Database(settings.db_url, durable=False)  # results are recomputable from the durably stored frames
    if settings.run_migrations:
        while True:  # a worker started while the database restarts waits for it instead of exiting
            try:
                db.migrate()
                break
            except ServiceError as err:
                log.warning("%s; retrying in 2 s", err)
                if (stop or threading.Event()).wait(2.0):
                    db.dispose()
                    return
    warm_up_pipelines()
    worker = Worker(db, settings)
    log.info("worker %s on %s", worker.owner, db.safe_url())
    try:
        worker.run(stop)
    finally:
        db.dispose()
