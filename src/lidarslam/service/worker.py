"""The worker: claims sessions with pending frames under a lease and runs their pipelines.

Design (one transaction per processed group of frames, so a worker killed at any moment leaves nothing half-done):

1. **Claim** a session whose next frame is stored and whose lease has expired (:mod:`lidarslam.service.leases`).
2. **Restore** the pipeline: the in-memory copy if this worker processed the session last, else the checkpoint
   (the pickled pipeline after frame ``c``), then a deterministic replay of the stored frames ``c+1 .. next_seq-1``
   whose results are already committed.
3. **Process** frames in sequence order, only the next contiguous one; out-of-order uploads wait for the gap.
   Each result is committed in ONE transaction (:func:`lidarslam.service.worker_store.commit_results`) with the
   lease renewal, and every ``checkpoint_every`` frames or ``checkpoint_interval_s`` seconds the checkpoint of
   the pipeline, and the live map's delta of the group. A frame still running after ``frame_budget_s`` is stopped
   (:mod:`lidarslam.service.frame_budget`), committed as failed, and the pipeline rebuilt without it.
4. When the session has no next frame, release the lease. The checkpoint of its last frame is written at once
   only when it is due by the rule of step 3 (or the session has none yet); else when the session stays idle for
   ``checkpoint_interval_s`` (a live 10 Hz session would otherwise write its whole state after every frame: MBs
   for a 3D map). Checkpoints are a shortcut only: a resumed session replays the committed frames after the last.
"""

from __future__ import annotations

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
from typing import Any

from sqlalchemy.exc import DBAPIError, OperationalError

from lidarslam.errors import LidarSlamError, ServiceError
from lidarslam.service import store
from lidarslam.service.db import CorruptDatabaseError, Database, is_corruption
from lidarslam.service.frame_budget import FrameBudget, FrameOverBudget, over_budget_error
from lidarslam.service.leases import LeaseLostError, Leases
from lidarslam.service.pipelines import Pipeline, PipelineUnavailableError, new_pipeline, warm_up_pipelines
from lidarslam.service.settings import Settings
from lidarslam.service.worker_store import (
    Result,
    commit_checkpoint,
    commit_results,
    committed_frames,
    next_frames,
    next_seq_of,
    over_budget_seqs,
    session_to_process,
)

__all__ = ["LeaseLostError", "Worker", "WorkerStats", "run_worker_forever"]

log = logging.getLogger("lidarslam.worker")
GROUP_S = 0.05
# A checkpoint waits until this many times its last cost has passed since it (checkpoints <= ~10 % of the time).
CHECKPOINT_COST_FACTOR = 10.0


@dataclass
class WorkerStats:
    frames: int = 0
    replayed: int = 0
    checkpoints: int = 0
    claims: int = 0
    lease_lost: int = 0
    db_errors: int = 0
    over_budget: int = 0


@dataclass
class _Run:
    """One session's processing by :meth:`Worker.process`: its pipeline, where it is, its checkpoint's state."""

    sid: str
    kind: str
    params: dict[str, Any]
    pipeline: Pipeline
    next_seq: int
    ckpt_seq: int | None
    last_ckpt_time: float  # monotonic time of the last checkpoint
    ckpt_cost_s: float  # what it cost
    processed: int = 0


class Worker:
    """Processes pending frames of any session; several workers (processes, machines) can share one database."""

    def __init__(self, db: Database, settings: Settings, *, owner: str | None = None, cache_size: int = 8) -> None:
        self.db = db
        self.settings = settings
        owner = owner or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.leases = Leases(db, owner, settings.lease_s)
        self.stats = WorkerStats()
        self._cache: OrderedDict[str, tuple[int, Pipeline]] = OrderedDict()
        self._cache_size = cache_size
        # Per session: (monotonic time of its last checkpoint, what that checkpoint cost, s).
        self._ckpt_meta: dict[str, tuple[float, float]] = {}
        # Sessions whose newest processed frame has no checkpoint yet: sid -> (seq, monotonic time processed).
        self._unsaved: dict[str, tuple[int, float]] = {}
        self.budget = FrameBudget(settings.frame_budget_s)

    @property
    def owner(self) -> str:
        """This worker's name in the leases and pose rows: host:pid:random."""
        return self.leases.owner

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
                if is_corruption(err):  # a damaged file is not an outage: stop instead of retrying for ever
                    raise CorruptDatabaseError(f"database is corrupt: {self.db.location()} ({err})") from err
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

    def claim(self) -> str | None:
        """A session with a pending next frame, now leased to this worker (see :meth:`Leases.claim_next`)."""
        return self.leases.claim_next()

    def release(self, sid: str, backoff_s: float = 0.0) -> None:
        """Give the session back; ``backoff_s`` > 0 keeps every worker off it for that long."""
        self.leases.release(sid, backoff_s)

    # ---------------------------------------------------------------- processing
    def process(self, sid: str, stop: threading.Event | None = None) -> int:
        """Process the session's contiguous pending frames (until ``stop``, or half its lease, has passed);
        returns how many were processed."""
        kind, params, next_seq, ckpt_seq = session_to_process(self.db, sid)
        pipeline, ckpt_seq = self._restore(sid, kind, params, next_seq, ckpt_seq)
        last_ckpt_time, ckpt_cost_s = self._ckpt_meta.get(sid, (time.monotonic(), 0.0))
        run = _Run(sid, kind, params, pipeline, next_seq, ckpt_seq, last_ckpt_time, ckpt_cost_s)
        unsaved = self._unsaved.pop(sid, None)
        lease_deadline = time.monotonic() + self.settings.lease_s * 0.5
        while stop is None or not stop.is_set():
            frames = next_frames(self.db, sid, run.next_seq)
            if not frames:
                break
            self._process_frames(run, frames)
            if time.monotonic() > lease_deadline:
                break  # let other sessions have their turn; the lease is renewed with every commit anyway
        self._settle_checkpoint(run, unsaved)
        self._trim_cache(sid)
        self.release(sid)
        return run.processed

    def _process_frames(self, run: _Run, frames: list[tuple[int, float, str, bytes]]) -> None:
        """The frames through the pipeline, committed in groups (one transaction per ~GROUP_S of work in a
        backlog; a live frame alone)."""
        group: list[Result] = []
        details: dict[int, dict[str, Any]] = {}  # a session in a map: each frame's localization
        group_start = time.monotonic()
        for k, (seq, stamp, encoding, payload) in enumerate(frames):
            pose, error, stopped = self._run_budgeted(run.pipeline, seq, encoding, payload)
            group.append((seq, stamp, pose, error))
            if run.pipeline.detail is not None and not stopped:
                details[seq] = run.pipeline.detail
            if stopped:
                self._rebuild_after_stop(run, seq, group, details)
                return
            if k < len(frames) - 1 and time.monotonic() - group_start < GROUP_S:
                continue
            self._commit_group(run, seq, group, details)
            group, details = [], {}
            group_start = time.monotonic()

    def _commit_group(self, run: _Run, seq: int, group: list[Result], details: dict[int, dict[str, Any]]) -> None:
        """The group's results, its live map delta and, when due, the checkpoint after ``seq``, in one
        transaction. Due every N frames or T seconds, but never more than ~10 % of the time on checkpoints (a
        3D map's pickle grows to many MB): the frames after a checkpoint are replayed on resume anyway."""
        sid, pipeline = run.sid, run.pipeline
        elapsed = time.monotonic() - run.last_ckpt_time
        due = elapsed >= CHECKPOINT_COST_FACTOR * run.ckpt_cost_s and (
            seq - (run.ckpt_seq if run.ckpt_seq is not None else -1) >= self.settings.checkpoint_every
            or elapsed >= self.settings.checkpoint_interval_s
        )
        t0 = time.monotonic()
        delta = pipeline.take_map_delta()  # before the pickle: nothing pending goes into a checkpoint
        state = pickle.dumps(pipeline, protocol=pickle.HIGHEST_PROTOCOL) if due else None
        commit_results(self.db, self.leases, sid, group, state, delta, details)
        self._cache[sid] = (seq, pipeline)
        if state is not None:
            run.ckpt_seq, run.last_ckpt_time = seq, time.monotonic()
            run.ckpt_cost_s = run.last_ckpt_time - t0
            self._ckpt_meta[sid] = (run.last_ckpt_time, run.ckpt_cost_s)
            self.stats.checkpoints += 1
        run.next_seq = seq + 1
        run.processed += len(group)
        self.stats.frames += len(group)

    def _rebuild_after_stop(self, run: _Run, seq: int, group: list[Result], details: dict[int, dict[str, Any]]) -> None:
        """Stopped mid-frame ``seq``, the pipeline's state is unknown: commit the frame as failed (with the ones
        before it in the group, without their map delta), then rebuild the pipeline from the checkpoint and the
        committed frames, skipping the stopped ones."""
        sid = run.sid
        commit_results(self.db, self.leases, sid, group, None, None, details)
        run.processed += len(group)
        self.stats.frames += len(group)
        run.next_seq = seq + 1
        self._cache.pop(sid, None)
        run.pipeline, _ = self._restore(sid, run.kind, run.params, run.next_seq, run.ckpt_seq)
        run.pipeline.live.full_due = True  # the frames committed with the stopped one sent no map delta
        # A checkpoint of the rebuilt state at once: another stop then replays nothing.
        self._checkpoint(sid, seq, run.pipeline)
        run.ckpt_seq, (run.last_ckpt_time, run.ckpt_cost_s) = seq, self._ckpt_meta[sid]
        self._cache[sid] = (seq, run.pipeline)

    def _settle_checkpoint(self, run: _Run, unsaved: tuple[int, float] | None) -> None:
        """After the frames: the checkpoint of the newest one now (the session's first, or one a dead worker
        left missing), or noted as due once the session stays idle (:meth:`flush_checkpoints`)."""
        sid, processed, next_seq, ckpt_seq = run.sid, run.processed, run.next_seq, run.ckpt_seq
        if not processed and unsaved is not None:
            self._unsaved[sid] = unsaved
        elif not processed and next_seq > 0 and ckpt_seq != next_seq - 1:
            # Claimed for its missing checkpoint (the worker that processed it died first): replayed, write it.
            self._checkpoint(sid, next_seq - 1, run.pipeline)
        if processed and ckpt_seq != next_seq - 1:
            if ckpt_seq is None:  # a first checkpoint at once: downloads need one
                self._checkpoint(sid, next_seq - 1, run.pipeline)
            else:
                self._unsaved[sid] = (next_seq - 1, time.monotonic())

    def _trim_cache(self, sid: str) -> None:
        """``sid`` the newest of the cached pipelines; the oldest beyond ``cache_size`` checkpointed and dropped."""
        if sid in self._cache:
            self._cache.move_to_end(sid)
        while len(self._cache) > self._cache_size:
            old = next(iter(self._cache))
            if old in self._unsaved:
                self.flush_checkpoints(idle_s=0.0, only=old)
            self._cache.pop(old, None)
            self._unsaved.pop(old, None)

    # ---------------------------------------------------------------- checkpoints
    def _checkpoint(self, sid: str, seq: int, pipeline: Pipeline) -> None:
        """The checkpoint after frame ``seq`` (the caller holds the lease)."""
        t0 = time.monotonic()
        commit_checkpoint(self.db, self.leases, sid, seq, pickle.dumps(pipeline, protocol=pickle.HIGHEST_PROTOCOL))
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
            if cached is None or cached[0] != seq or not self.leases.claim(sid):
                continue
            try:
                if next_seq_of(self.db, sid) == seq + 1:
                    self._checkpoint(sid, seq, cached[1])
                    written += 1
            except LeaseLostError:
                pass
            finally:
                self.release(sid)
        return written

    def _restore(
        self, sid: str, kind: str, params: dict[str, object], next_seq: int, ckpt_seq: int | None
    ) -> tuple[Pipeline, int | None]:
        cached = self._cache.get(sid)
        if cached is not None and cached[0] == next_seq - 1:
            return cached[1], ckpt_seq
        self._cache.pop(sid, None)
        start = -1
        pipeline: Pipeline | None = None
        checkpoint = store.load_checkpoint(self.db, sid) if ckpt_seq is not None else None
        if checkpoint is not None:
            try:
                pipeline, start = pickle.loads(checkpoint[1]), checkpoint[0]
            except Exception as err:  # written by another version of the code: rebuild from the frames
                log.warning("session %s: checkpoint at seq %d unusable (%s); replaying from 0", sid, checkpoint[0], err)
                pipeline, start, ckpt_seq = None, -1, None
        if pipeline is None:
            base = store.load_base_map(self.db, sid) if params.get("map") else None
            if params.get("map") and base is None:
                raise PipelineUnavailableError(f"session {sid} was created in a map that is not stored with it")
            pipeline = new_pipeline(kind, params, base)
        pipeline.prepare()  # slow lazy parts (a relocalization map) outside the frames' time budget
        # Deterministic replay of the frames committed after the checkpoint, without those stopped over budget.
        seq = start + 1
        stopped = over_budget_seqs(self.db, sid, seq, next_seq)
        while seq < next_seq:
            rows = committed_frames(self.db, sid, seq, next_seq)
            if not rows:
                break
            for row_seq, encoding, payload in rows:
                if row_seq not in stopped:
                    self._run_frame(pipeline, row_seq, encoding, payload)
                    self.stats.replayed += 1
                seq = row_seq + 1
        pipeline.take_map_delta()  # the replayed frames' map updates were committed with their poses
        return pipeline, ckpt_seq

    def _run_budgeted(
        self, pipeline: Pipeline, seq: int, encoding: str, payload: bytes
    ) -> tuple[list[float] | None, str | None, bool]:
        """(pose, error, stopped): the frame through :meth:`_run_frame` within ``settings.frame_budget_s``; a frame
        stopped there (``stopped`` True) gets pose None and the error :func:`over_budget_error`."""
        t0 = time.monotonic()
        try:
            pose, error = self.budget.run(lambda: self._run_frame(pipeline, seq, encoding, payload))
            return pose, error, False
        except FrameOverBudget:
            self.stats.over_budget += 1
            error = over_budget_error(seq, self.budget.budget_s, time.monotonic() - t0)
            log.warning("session frame stopped: %s", error)
            return None, error, True

    def _run_frame(
        self, pipeline: Pipeline, seq: int, encoding: str, payload: bytes
    ) -> tuple[list[float] | None, str | None]:
        try:
            _stamp, T = pipeline.add(encoding, payload, seq=seq)
            if T is None:  # not localized in the session's map: no pose, and no error (``pipeline.detail``)
                return None, None
            return [float(v) for v in T.reshape(-1)], None
        except Exception as err:
            if self.budget.fired:  # the budget's stop, come out of compiled code as another error
                raise FrameOverBudget from err
            if isinstance(err, LidarSlamError):
                return None, f"frame {seq}: {err}"
            # a pipeline bug must not stall the session: record it against the frame
            log.error("frame %d raised:\n%s", seq, traceback.format_exc())
            return None, f"frame {seq}: internal error {type(err).__name__}: {err}"


def run_worker_forever(settings: Settings, stop: threading.Event | None = None) -> None:
    """Entry point of ``lidarslam worker``: migrate, then work until stopped."""
    db = Database(settings.db_url, durable=False)  # results are recomputable from the durably stored frames
    if settings.run_migrations:
        while True:  # a worker started while the database restarts waits for it instead of exiting
            try:
                db.check_integrity()  # a damaged database: CorruptDatabaseError, not an outage to wait out
                db.migrate()
                break
            except CorruptDatabaseError:
                raise
            except ServiceError as err:
                log.warning("%s; retrying in 2 s", err)
                if (stop or threading.Event()).wait(2.0):
                    db.dispose()
                    return
    warm_up_pipelines()
    if settings.frame_budget_s <= 0 or settings.frame_budget_s >= settings.lease_s:
        log.warning("frame budget %g s, lease %g s: a frame may outlive its lease (another worker then takes the "
                    "session over)", settings.frame_budget_s, settings.lease_s)  # fmt: skip
    worker = Worker(db, settings)
    log.info("worker %s on %s (frame budget %g s)", worker.owner, db.safe_url(), settings.frame_budget_s)
    try:
        worker.run(stop)
    finally:
        worker.budget.close()
        db.dispose()
