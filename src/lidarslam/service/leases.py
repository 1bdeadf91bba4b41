"""Leases on sessions (the ``leases`` table): a worker processes a session only while it holds its lease.

Claiming picks a session whose next frame (``frames.seq == sessions.next_seq``) is stored and whose lease has
expired, or one whose newest processed frame has no checkpoint and whose lease has lain unclaimed for
``orphan_s`` (the worker that processed it died before its idle checkpoint: another one replays and writes it).
On PostgreSQL ``SELECT ... FOR UPDATE OF leases SKIP LOCKED`` so concurrent workers never wait on each other, on
SQLite the same SELECT inside ``BEGIN IMMEDIATE`` plus a conditional UPDATE. Every commit of a worker renews its
lease fenced on ``owner`` (:meth:`Leases.renew`): a worker that lost its lease cannot commit.
"""

from __future__ import annotations

import time

from sqlalchemy import Select, and_, or_, select, update
from sqlalchemy.orm import Session

from lidarslam.service.db import Database
from lidarslam.service.models import CheckpointRow, FrameRow, LeaseRow, SessionRow


class LeaseLostError(Exception):
    """Another worker owns the session now (or it was deleted): drop the work in memory."""


class Leases:
    """The leases of one worker, ``owner``, each valid for ``lease_s`` seconds after its last renewal."""

    def __init__(self, db: Database, owner: str, lease_s: float, orphan_s: float | None = None) -> None:
        self.db = db
        self.owner = owner
        self.lease_s = lease_s
        self.orphan_s = orphan_s if orphan_s is not None else 3.0 * lease_s

    def claim_next(self) -> str | None:
        """The id of a session with a pending next frame whose lease this worker now holds, or None."""
        now = time.time()
        with self.db.read() as s:  # idle polls stay reads: on SQLite no write lock unless there is work
            if s.scalar(_claimable(now, self.orphan_s).limit(1)) is None:
                return None
        with self.db.session() as s:
            query = _claimable(now, self.orphan_s).order_by(LeaseRow.expires_at).limit(1)
            if self.db.dialect == "postgresql":
                query = query.with_for_update(skip_locked=True, of=LeaseRow)
            sid = s.scalar(query)
            if sid is None or not self._take(s, sid, now):
                return None
        return str(sid)

    def claim(self, sid: str) -> bool:
        """The lease of this one session, if nobody holds it."""
        now = time.time()
        with self.db.session() as s:
            return self._take(s, sid, now)

    def release(self, sid: str, backoff_s: float = 0.0) -> None:
        """Give the session back; ``backoff_s`` > 0 keeps every worker off it for that long."""
        expires = time.time() + backoff_s if backoff_s > 0 else time.time() - self.lease_s
        with self.db.session() as s:
            s.execute(
                update(LeaseRow)
                .where(LeaseRow.session_id == sid, LeaseRow.owner == self.owner)
                .values(owner=None, expires_at=expires)
            )

    def renew(self, s: Session, sid: str) -> None:
        """Extend the lease inside the transaction ``s`` that commits results; LeaseLostError if it is not ours."""
        renewed = s.execute(
            update(LeaseRow)
            .where(LeaseRow.session_id == sid, LeaseRow.owner == self.owner)
            .values(expires_at=time.time() + self.lease_s)
        )
        if renewed.rowcount != 1:  # type: ignore[attr-defined]
            raise LeaseLostError(sid)

    def _take(self, s: Session, sid: str, now: float) -> bool:
        """Take the session's lease if it has expired (the conditional UPDATE decides between racing workers)."""
        result = s.execute(
            update(LeaseRow)
            .where(LeaseRow.session_id == sid, LeaseRow.expires_at < now)
            .values(owner=self.owner, expires_at=now + self.lease_s)
        )
        return bool(result.rowcount == 1)  # type: ignore[attr-defined]


def _claimable(now: float, orphan_s: float) -> Select[str]:
    """Sessions whose lease has expired and whose next frame is stored, or whose checkpoint lags behind their
    processed frames with the lease unclaimed for ``orphan_s``."""
    pending = (
        select(FrameRow.seq)
        .where(FrameRow.session_id == SessionRow.id, FrameRow.seq == SessionRow.next_seq)
        .exists()
    )
    ckpt_seq = select(CheckpointRow.seq).where(CheckpointRow.session_id == SessionRow.id).scalar_subquery()
    orphaned = and_(
        SessionRow.next_seq > 0,
        or_(ckpt_seq.is_(None), ckpt_seq < SessionRow.next_seq - 1),
        LeaseRow.expires_at < now - orphan_s,
    )
    return (
        select(LeaseRow.session_id)
        .join(SessionRow, SessionRow.id == LeaseRow.session_id)
        .where(LeaseRow.expires_at < now, or_(pending, orphaned))
    )
