"""The worker's side of the database: the frames it reads, and the results it commits.

One transaction per group of results (:func:`commit_results`): the lease renewal (fenced on the owner), ``next_seq``
advanced by a conditional UPDATE, the pose rows (unique on session+seq), optionally the checkpoint of the pipeline
after the last frame, and the live map's delta over the group (a ``map_updates`` row; a full refresh after a loop
closure deletes the older ones). A worker killed at any moment leaves nothing half-done.
"""

from __future__ import annotations

import json
import time
from typing import Any

from sqlalchemy import delete, insert, select, update
from sqlalchemy.orm import Session

from lidarslam.service.db import Database
from lidarslam.service.frame_budget import OVER_BUDGET
from lidarslam.service.leases import LeaseLostError, Leases
from lidarslam.service.live_map import MapDelta
from lidarslam.service.models import CheckpointRow, FrameRow, MapUpdateRow, PoseRow, SessionRow

BATCH = 16  # frames read per query
# One processed frame: (seq, stamp, T_world_sensor row-major or None, error or None).
Result = tuple[int, float, "list[float] | None", "str | None"]
# One stored frame: (seq, stamp, encoding, payload).
StoredFrame = tuple[int, float, str, bytes]


def session_to_process(db: Database, sid: str) -> tuple[str, dict[str, Any], int, int | None]:
    """The session's kind, parameters, next sequence number to process and checkpoint seq (None: none yet)."""
    with db.read() as s:
        row = s.get(SessionRow, sid)
        if row is None:
            raise LeaseLostError(sid)
        ckpt_seq = s.scalar(select(CheckpointRow.seq).where(CheckpointRow.session_id == sid))
        return row.kind, json.loads(row.params_json), row.next_seq, ckpt_seq


def next_seq_of(db: Database, sid: str) -> int | None:
    with db.read() as s:
        return s.scalar(select(SessionRow.next_seq).where(SessionRow.id == sid))


def next_frames(db: Database, sid: str, next_seq: int) -> list[StoredFrame]:
    """Up to BATCH stored frames from ``next_seq`` on, only the contiguous run: an out-of-order frame waits for
    the gap to fill."""
    with db.read() as s:
        rows = s.execute(
            select(FrameRow.seq, FrameRow.stamp, FrameRow.encoding, FrameRow.payload)
            .where(FrameRow.session_id == sid, FrameRow.seq >= next_seq, FrameRow.seq < next_seq + BATCH)
            .order_by(FrameRow.seq)
        ).all()
    out: list[StoredFrame] = []
    for r in rows:
        if r.seq != next_seq + len(out):
            break
        out.append((r.seq, r.stamp, r.encoding, r.payload))
    return out


def committed_frames(db: Database, sid: str, first: int, stop: int) -> list[tuple[int, str, bytes]]:
    """Up to BATCH stored frames (seq, encoding, payload) with ``first <= seq < stop``, in order (for a replay)."""
    with db.read() as s:
        rows = s.execute(
            select(FrameRow.seq, FrameRow.encoding, FrameRow.payload)
            .where(FrameRow.session_id == sid, FrameRow.seq >= first, FrameRow.seq < stop)
            .order_by(FrameRow.seq)
            .limit(BATCH)
        ).all()
    return [(r.seq, r.encoding, r.payload) for r in rows]


def over_budget_seqs(db: Database, sid: str, first: int, stop: int) -> set[int]:
    """The seqs in ``first <= seq < stop`` whose frame the worker stopped over its time budget (a replay skips
    them: the pipeline that went on had them rolled back)."""
    with db.read() as s:
        rows = s.scalars(
            select(PoseRow.seq).where(
                PoseRow.session_id == sid,
                PoseRow.seq >= first,
                PoseRow.seq < stop,
                PoseRow.pose_json.is_(None),
                PoseRow.error.like(f"frame %: {OVER_BUDGET} %"),
            )
        ).all()
    return {int(v) for v in rows}


def commit_results(
    db: Database,
    leases: Leases,
    sid: str,
    group: list[Result],
    state: bytes | None,
    delta: MapDelta | None = None,
    details: dict[int, dict[str, Any]] | None = None,
) -> None:
    """Consecutive results, optionally the checkpoint ``state`` after the last and the live map's ``delta`` over
    the group, atomically; LeaseLostError when the lease is no longer ours or another worker advanced the session.
    ``details``: per seq, a session in a map's localization of the frame (``status``, ``score``, ``reason``)."""
    details = details or {}
    now = time.time()
    first, last = group[0][0], group[-1][0]
    with db.session() as s:
        leases.renew(s, sid)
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
                "worker": leases.owner[:100],
                "localization": details.get(seq, {}).get("status"),
                "score": details.get(seq, {}).get("score"),
                "reason": details.get(seq, {}).get("reason"),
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
            _put_checkpoint(s, sid, last, state, now)


def commit_checkpoint(db: Database, leases: Leases, sid: str, seq: int, state: bytes) -> None:
    """The checkpoint ``state`` after frame ``seq`` alone (its results are committed already)."""
    with db.session() as s:
        leases.renew(s, sid)
        _put_checkpoint(s, sid, seq, state, time.time())


def _put_checkpoint(s: Session, sid: str, seq: int, state: bytes, now: float) -> None:
    row = s.get(CheckpointRow, sid)
    if row is None:
        s.add(CheckpointRow(session_id=sid, seq=seq, state=state, created_at=now))
    else:
        row.seq, row.state, row.created_at = seq, state, now
