"""Database operations of the API: sessions, tokens, idempotent frame storage, status, deletion.

Every function runs one transaction; a frame is acknowledged only after its transaction committed.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
import time
import uuid
from dataclasses import dataclass
from typing import Any

from sqlalchemy import bindparam, delete, func, select, update

from lidarslam.service.codec import UploadError
from lidarslam.service.db import Database
from lidarslam.service.in_map import BaseMap
from lidarslam.service.ingest import Ack
from lidarslam.service.models import (
    CheckpointRow,
    FrameRow,
    LeaseRow,
    MapUpdateRow,
    PoseRow,
    SessionMapRow,
    SessionRow,
    UploadChunkRow,
    UploadRow,
)

SESSION_TABLES = (LeaseRow, CheckpointRow, MapUpdateRow, PoseRow, FrameRow, SessionMapRow)


def hash_token(token: str) -> str:
    """Tokens are stored as their sha256 hex digest only."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def token_matches(token: str, digest: str) -> bool:
    return hmac.compare_digest(hash_token(token), digest)


@dataclass(frozen=True)
class SessionInfo:
    id: str
    kind: str
    params: dict[str, Any]
    token_sha256: str
    revoked: bool
    token_expires_at: float | None


class QuotaError(UploadError):
    """A refusal that waiting does not clear (a quota reached): 429 without Retry-After."""

    retry = False


def create_session(
    db: Database,
    kind: str,
    params: dict[str, Any],
    name: str,
    *,
    max_sessions: int,
    token_ttl_s: float | None,
    client: str | None = None,
    max_per_client: int | None = None,
    idle_s: float | None = None,
    token_sha256: str | None = None,
    base_map: BaseMap | None = None,
) -> tuple[str, str]:
    """A new session: returns (id, token); the token is shown once and stored hashed. At most ``max_sessions`` in
    all and ``max_per_client`` created by ``client``; when either is reached, sessions idle (nothing uploaded or
    processed) for ``idle_s`` are deleted first, then QuotaError 429 if still full. ``token_sha256``: the hash
    of a token made already (an archive upload's, so its page views the session it became); the token returned
    is then "". ``base_map``: the map the session is created in, stored with it."""
    sid = uuid.uuid4().hex
    token = "" if token_sha256 else secrets.token_urlsafe(32)
    now = time.time()
    with db.session() as s:
        count = s.scalar(select(func.count()).select_from(SessionRow)) or 0
        mine = 0
        if client is not None and max_per_client is not None:
            mine = s.scalar(select(func.count()).select_from(SessionRow).where(SessionRow.client == client)) or 0
        full = count >= max_sessions or (max_per_client is not None and mine >= max_per_client)
        if full and idle_s is not None:
            expired = _delete_idle(s, now - idle_s, None if count >= max_sessions else client)
            count -= expired
            mine = s.scalar(select(func.count()).select_from(SessionRow).where(SessionRow.client == client)) or 0
        if count >= max_sessions:
            raise QuotaError(f"the server holds {count} sessions, the limit; delete some first", 429, "sessions")
        if max_per_client is not None and mine >= max_per_client:
            raise QuotaError(f"{client} created {mine} sessions, the limit a client; delete some first (idle ones"
                             f" expire after {idle_s or 0:g} s)", 429, "sessions")  # fmt: skip
        s.add(
            SessionRow(
                id=sid,
                kind=kind,
                token_sha256=token_sha256 or hash_token(token),
                params_json=json.dumps(params),
                name=name,
                created_at=now,
                updated_at=now,
                frames_received=0,
                next_seq=0,
                errors=0,
                revoked=False,
                token_expires_at=None if token_ttl_s is None else now + token_ttl_s,
                client=None if client is None else client[:64],
            )
        )
        s.flush()
        s.add(LeaseRow(session_id=sid, owner=None, expires_at=0.0))
        if base_map is not None:
            s.add(SessionMapRow(session_id=sid, map_session_id=base_map.session, map_seq=base_map.seq,
                                mode=base_map.mode, encoding=base_map.encoding, payload=base_map.payload,
                                created_at=now))  # fmt: skip
    return sid, token


def load_base_map(db: Database, sid: str) -> BaseMap | None:
    """The map session ``sid`` was created in, or None."""
    with db.read() as s:
        row = s.get(SessionMapRow, sid)
        if row is None:
            return None
        return BaseMap(row.map_session_id, row.map_seq, row.mode, row.encoding, bytes(row.payload))


def session_kind(db: Database, sid: str) -> str | None:
    """The kind of a session ("lidar2d" or "depth"), None when there is no such session."""
    with db.read() as s:
        return s.scalar(select(SessionRow.kind).where(SessionRow.id == sid))


def _delete_idle(s: Any, before: float, client: str | None) -> int:
    """Delete the sessions (of ``client``, or anyone's) not updated since ``before``; returns how many."""
    query = select(SessionRow.id).where(SessionRow.updated_at < before)
    if client is not None:
        query = query.where(SessionRow.client == client)
    ids = list(s.scalars(query.limit(1000)))
    if ids:
        for table in SESSION_TABLES:
            s.execute(delete(table).where(table.session_id.in_(ids)))
        s.execute(delete(SessionRow).where(SessionRow.id.in_(ids)))
    return len(ids)


def get_session(db: Database, sid: str) -> SessionInfo | None:
    with db.read() as s:
        row = s.get(SessionRow, sid)
        if row is None:
            return None
        return SessionInfo(
            row.id, row.kind, json.loads(row.params_json), row.token_sha256, row.revoked, row.token_expires_at
        )


def rotate_token(db: Database, sid: str) -> str:
    """A fresh token for the session; the old one stops working at once."""
    token = secrets.token_urlsafe(32)
    with db.session() as s:
        s.execute(update(SessionRow).where(SessionRow.id == sid).values(token_sha256=hash_token(token)))
    return token


def store_frame(db: Database, sid: str, seq: int, stamp: float, encoding: str, payload: bytes) -> Ack:
    """Store one frame once (the API's group-commit path with a batch of one): the same (seq, content) again
    returns the same ack; other content under a used seq raises UploadError 409."""
    from lidarslam.service.ingest import FrameWriter, commit_frames

    item = FrameWriter.pending(sid, seq, stamp, encoding, payload)
    commit_frames(db, [item])
    if isinstance(item.result, BaseException):
        raise item.result
    assert item.result is not None
    return item.result


def session_status(db: Database, sid: str) -> dict[str, Any] | None:
    """Counts, the current pose and errors of one session."""
    now = time.time()
    with db.read() as s:
        row = s.get(SessionRow, sid)
        if row is None:
            return None
        processed = s.scalar(select(func.count()).select_from(PoseRow).where(PoseRow.session_id == sid)) or 0
        ckpt = s.scalar(select(CheckpointRow.seq).where(CheckpointRow.session_id == sid))
        lease = s.get(LeaseRow, sid)
        next_present = s.scalar(
            select(func.count()).select_from(FrameRow).where(FrameRow.session_id == sid, FrameRow.seq == row.next_seq)
        )
        base = s.execute(
            select(SessionMapRow.map_session_id, SessionMapRow.map_seq, SessionMapRow.mode).where(
                SessionMapRow.session_id == sid
            )
        ).first()
        localization = None
        if base is not None:
            localization = _localization_summary(s, sid)
        last_error = s.scalars(
            select(PoseRow.error)
            .where(PoseRow.session_id == sid, PoseRow.error.is_not(None))
            .order_by(PoseRow.seq.desc())
            .limit(1)
        ).first()
    pending = row.frames_received - processed
    in_map: dict[str, Any] = {}
    if base is not None:
        in_map = {"map": {"session": base.map_session_id, "seq": base.map_seq, "mode": base.mode},
                  "localization": localization}  # fmt: skip
    return {
        "id": row.id,
        "kind": row.kind,
        "name": row.name,
        "created_at": row.created_at,
        "updated_at": row.updated_at,
        "frames_received": row.frames_received,
        "frames_processed": processed,
        "frames_pending": pending,
        "next_seq": row.next_seq,
        "waiting_for_seq": row.next_seq if pending > 0 and not next_present else None,
        "errors": row.errors,
        "last_error": last_error,
        "pose": json.loads(row.last_pose_json) if row.last_pose_json else None,
        "checkpoint_seq": ckpt,
        "worker": lease.owner if lease is not None and lease.expires_at > now else None,
        "params": json.loads(row.params_json),
        **in_map,
    }


def _localization_summary(s: Any, sid: str) -> dict[str, Any]:
    """A session in a map: its newest frame's localization and how many frames had each status."""
    newest = s.execute(
        select(PoseRow.seq, PoseRow.localization, PoseRow.score, PoseRow.reason)
        .where(PoseRow.session_id == sid, PoseRow.localization.is_not(None))
        .order_by(PoseRow.seq.desc())
        .limit(1)
    ).first()
    counts = dict(
        s.execute(
            select(PoseRow.localization, func.count())
            .where(PoseRow.session_id == sid, PoseRow.localization.is_not(None))
            .group_by(PoseRow.localization)
        ).all()
    )
    out: dict[str, Any] = {"status": None, "seq": None, "score": None, "counts": {k: int(v) for k, v in counts.items()}}
    if newest is not None:
        out.update(status=newest.localization, seq=newest.seq, score=newest.score)
        if newest.reason:
            out["reason"] = newest.reason
    return out


def list_sessions(db: Database) -> list[dict[str, Any]]:
    with db.read() as s:
        rows = s.execute(
            select(
                SessionRow.id,
                SessionRow.kind,
                SessionRow.name,
                SessionRow.created_at,
                SessionRow.frames_received,
                SessionRow.next_seq,
                SessionRow.errors,
            ).order_by(SessionRow.created_at.desc())
        ).all()
    return [
        {
            "id": r.id,
            "kind": r.kind,
            "name": r.name,
            "created_at": r.created_at,
            "frames_received": r.frames_received,
            "next_seq": r.next_seq,
            "errors": r.errors,
        }
        for r in rows
    ]


def delete_session(db: Database, sid: str) -> bool:
    """Delete a session and everything stored for it; False when it did not exist."""
    with db.session() as s:
        for table in SESSION_TABLES:
            s.execute(delete(table).where(table.session_id == sid))
        result = s.execute(delete(SessionRow).where(SessionRow.id == sid))
    return bool(result.rowcount)  # type: ignore[attr-defined]


def clear_all(db: Database) -> int:
    """The seed's 'clear the database': every session and its data. Returns how many sessions were deleted."""
    with db.session() as s:
        for table in SESSION_TABLES:
            s.execute(delete(table))
        result = s.execute(delete(SessionRow))
        for upload_table in (UploadChunkRow, UploadRow):  # the capture uploads too: everything
            s.execute(delete(upload_table))
    return int(result.rowcount)  # type: ignore[attr-defined]


def highest_seq(db: Database, sid: str) -> int:
    """The highest sequence number stored for the session, or the one before its next expected frame."""
    with db.read() as s:
        top = s.scalar(select(func.max(FrameRow.seq)).where(FrameRow.session_id == sid))
        nxt = s.scalar(select(SessionRow.next_seq).where(SessionRow.id == sid))
    return max(-1 if top is None else int(top), -1 if nxt is None else int(nxt) - 1)


def poses_after(db: Database, sid: str, after: int, limit: int) -> list[dict[str, Any]]:
    """Processed frames with seq > after, in order: seq, stamp, pose (16 numbers) or error."""
    with db.read() as s:
        rows = s.execute(
            select(
                PoseRow.seq,
                PoseRow.stamp,
                PoseRow.pose_json,
                PoseRow.error,
                PoseRow.localization,
                PoseRow.score,
                PoseRow.reason,
            )
            .where(PoseRow.session_id == sid, PoseRow.seq > after)
            .order_by(PoseRow.seq)
            .limit(limit)
        ).all()
    return [_pose_row(r) for r in rows]


def _pose_row(r: Any) -> dict[str, Any]:
    """One processed frame as the API gives it; with ``localization`` in a session localizing in a map."""
    out = {"seq": r.seq, "stamp": r.stamp, "pose": json.loads(r.pose_json) if r.pose_json else None, "error": r.error}
    if r.localization is not None:
        loc: dict[str, Any] = {"status": r.localization, "score": r.score}
        if r.reason:
            loc["reason"] = r.reason
        out["localization"] = loc
    return out


def map_updates_after(db: Database, sid: str, after: int, limit: int) -> list[tuple[int, bytes]]:
    """Live map deltas of the frames after ``after``, in order: (seq, JSON body). The first row of a session is
    a full one or its first delta (older rows are deleted when a full refresh is written)."""
    with db.read() as s:
        rows = s.execute(
            select(MapUpdateRow.seq, MapUpdateRow.payload)
            .where(MapUpdateRow.session_id == sid, MapUpdateRow.seq > after)
            .order_by(MapUpdateRow.seq)
            .limit(limit)
        ).all()
    return [(int(r.seq), bytes(r.payload)) for r in rows]


_SESSION_VERSIONS = (
    select(SessionRow.__table__.c.id, SessionRow.__table__.c.next_seq, SessionRow.__table__.c.errors,
           CheckpointRow.__table__.c.seq)
    .select_from(SessionRow.__table__.outerjoin(CheckpointRow.__table__,
                                                CheckpointRow.__table__.c.session_id == SessionRow.__table__.c.id))
    .where(SessionRow.__table__.c.id.in_(bindparam("sids", expanding=True)))
)  # fmt: skip


def session_versions(db: Database, sids: list[str]) -> dict[str, tuple[int, int, int | None]]:
    """(next_seq, errors, checkpoint seq) of each of the sessions that exist: what changes when a result (a pose,
    a failed frame, the map update committed with them) or a checkpoint is committed; not a frame received, which
    no event reports (a capture fed at 100 frames/s woke every stream for nothing). One query (the event streams'
    notifier, 50 times a second while any stream is open), built once and run on a Core connection: through an ORM
    session it cost 0.57 ms of CPU (0.15 ms so), 3.2 ms (1.9 ms) a 20 ms cycle with the thread hop on 2 cores."""
    with db.read_engine.connect() as conn:
        rows = conn.execute(_SESSION_VERSIONS, {"sids": sids}).all()
    return {r[0]: (int(r[1]), int(r[2]), None if r[3] is None else int(r[3])) for r in rows}


def checkpoint_seq(db: Database, sid: str) -> int | None:
    with db.read() as s:
        return s.scalar(select(CheckpointRow.seq).where(CheckpointRow.session_id == sid))


def load_checkpoint(db: Database, sid: str) -> tuple[int, bytes] | None:
    with db.read() as s:
        row = s.get(CheckpointRow, sid)
        return None if row is None else (row.seq, row.state)
