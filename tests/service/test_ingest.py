"""The frame writer's group commit: a batch judged frame by frame as if each were committed alone (new, a re-sent
duplicate, other content under a used seq, a deleted session), in one multi-row INSERT; and the feeder's read-ahead
of a capture's frames (in order, a reader's error at its frame, the reading thread stopped when left)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import select

from lidarslam.errors import ReaderError
from lidarslam.service import store
from lidarslam.service.captures import read_ahead
from lidarslam.service.codec import UploadError
from lidarslam.service.db import Database
from lidarslam.service.ingest import Ack, FrameWriter, PendingFrame, commit_frames
from lidarslam.service.models import FrameRow, SessionRow


@pytest.fixture
def db(tmp_path: Path) -> Database:
    database = Database(f"sqlite:///{tmp_path / 'ingest.db'}")
    database.migrate()
    return database


def session(db: Database) -> str:
    sid, _ = store.create_session(db, "depth", {}, "s", max_sessions=10, token_ttl_s=None)
    return sid


def frame(sid: str, seq: int, content: bytes) -> PendingFrame:
    return FrameWriter.pending(sid, seq, float(seq), "lsdp-v1", content)


def test_a_batch_is_judged_frame_by_frame_as_one_commit_each_would(db: Database) -> None:
    a, b = session(db), session(db)
    commit_frames(db, [frame(a, 0, b"zero")])  # committed before
    batch = [
        frame(a, 0, b"zero"),  # stored before: a duplicate
        frame(a, 1, b"one"),  # new
        frame(a, 1, b"one"),  # the same again in this batch: a duplicate of the one just inserted
        frame(a, 1, b"other"),  # other content under the seq inserted in this batch
        frame(a, 0, b"changed"),  # other content under the seq stored before
        frame(b, 1, b"one"),  # the same seq in another session: its own
        frame("gone", 0, b"x"),  # no such session
    ]
    commit_frames(db, batch)
    results = [item.result for item in batch]
    assert [type(r) for r in results] == [Ack, Ack, Ack, UploadError, UploadError, Ack, UploadError]
    assert [r.duplicate for r in results if isinstance(r, Ack)] == [True, False, True, False]
    assert [r.status for r in results if isinstance(r, UploadError)] == [409, 409, 404]
    assert "already stored with different content" in str(results[3])
    with db.read() as s:
        rows = s.execute(select(FrameRow.session_id, FrameRow.seq, FrameRow.payload).order_by(FrameRow.id)).all()
        counts = {sid: s.get(SessionRow, sid).frames_received for sid in (a, b)}  # type: ignore[union-attr]
    assert [(sid, seq, bytes(p)) for sid, seq, p in rows] == [(a, 0, b"zero"), (a, 1, b"one"), (b, 1, b"one")]
    assert counts == {a: 2, b: 1}  # each frame counted once


def test_a_group_submitted_together_is_committed_together(db: Database) -> None:
    sid = session(db)
    writer = FrameWriter(db)
    group = [frame(sid, seq, bytes([seq])) for seq in range(20)]
    writer.submit_many(group)
    for item in group:
        assert item.done.wait(30)
        assert isinstance(item.result, Ack) and not item.result.duplicate
    assert writer.batches == 1 and writer.frames == 20
    assert writer.store_sync(sid, 3, 3.0, "lsdp-v1", bytes([3])).duplicate


def test_read_ahead_gives_the_frames_in_order_and_the_readers_error_at_its_frame() -> None:
    class Frames:
        def __len__(self) -> int:
            return 10

        def __getitem__(self, i: int) -> int:
            if i == 6:
                raise ReaderError("frame 6: broken image")
            if i >= 10:
                raise IndexError(i)
            return i

    got: list[int] = []
    with pytest.raises(ReaderError, match="frame 6"):
        for f in read_ahead(Frames(), 3):  # type: ignore[arg-type]
            got.append(f)
    assert got == [0, 1, 2, 3, 4, 5]
    assert list(read_ahead(list(range(50)), 4)) == list(range(50))


def test_a_read_ahead_left_early_stops_its_thread() -> None:
    frames = read_ahead(list(range(1000)), 2)
    assert next(frames) == 0
    frames.close()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and any(t.name == "capture-read-ahead" for t in threading.enumerate()):
        time.sleep(0.05)
    assert not any(t.name == "capture-read-ahead" for t in threading.enumerate())
