"""Capture archives uploaded in resumable chunks (the viewer's drop zone), then fed into a session frame by frame.

The upload's state lives in the database (tables ``uploads`` and ``upload_chunks``), never in a process:

1. ``create_upload``: name, size, sha256; returns an id and a token (stored hashed; it becomes the session's).
2. ``put_chunk``: the bytes at ``offset``, accepted only when ``offset`` is what was received so far, in the same
   transaction that advances it: a chunk re-sent after a lost answer is refused (409), never stored twice, and a
   reloaded page asks for ``received`` and continues there.
3. ``prepare`` once the last byte came: the chunks joined and hashed, unpacked under the checks of
   :mod:`lidarslam.service.archive`, the capture read by the reader registries, a session opened.
4. :class:`Feeder` stores frame 0, 1, ... through the API's frame writer (the path of ``POST .../frames``, with its
   exactly-once sequence numbers; ``GROUP_FRAMES`` frames a commit, the next frames decoded meanwhile in a thread of
   their own) and records ``frames_fed`` as it goes; a feeder whose heartbeat stopped (a restarted server) is taken
   over and continues from there: frames it sends again are acknowledged as duplicates.

A refused archive leaves nothing behind but the refusal: its chunks are deleted, no session exists.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import secrets
import shutil
import tempfile
import threading
import time
import uuid
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import delete, func, select, update

from lidarslam.errors import LidarSlamError
from lidarslam.service import store
from lidarslam.service.api.bodies import check_depth_against_session, check_scan_against_session
from lidarslam.service.archive import capture_root, unpack
from lidarslam.service.captures import (
    LoadedCapture,
    UnknownCaptureError,
    add_imu_params,
    frame_upload,
    load_capture,
    read_ahead,
)
from lidarslam.service.codec import DEPTH_ENCODING, SCAN_ENCODING, ScanUpload, UploadError
from lidarslam.service.db import Database
from lidarslam.service.ingest import FrameWriter, PendingFrame
from lidarslam.service.models import UploadChunkRow, UploadRow
from lidarslam.service.settings import Limits, UploadLimits

log = logging.getLogger("lidarslam.service")
RECEIVING, FEEDING, DONE, FAILED = "receiving", "feeding", "done", "failed"
GROUP_FRAMES = 16  # frames the feeder hands the writer together, committed in one transaction
IN_FLIGHT = 32  # frames queued in the writer at once: the next group is read while the last one commits
READ_AHEAD = 8  # frames decoded ahead, in a thread of their own
HEARTBEAT_S = 0.5


@dataclass(frozen=True)
class UploadInfo:
    id: str
    token_sha256: str
    name: str
    size: int
    sha256: str | None
    received: int
    state: str
    error: str | None
    session_id: str | None
    kind: str | None
    format: str | None
    frames_total: int
    frames_fed: int
    updated_at: float

    def body(self, chunk_bytes: int) -> dict[str, Any]:
        """The JSON of ``GET /api/v1/uploads/{id}``."""
        return {"id": self.id, "name": self.name, "size": self.size, "sha256": self.sha256,
                "received": self.received, "chunk_bytes": chunk_bytes, "state": self.state, "error": self.error,
                "session": self.session_id, "kind": self.kind, "format": self.format,
                "frames_total": self.frames_total, "frames_fed": self.frames_fed}  # fmt: skip


def _info(row: UploadRow) -> UploadInfo:
    return UploadInfo(row.id, row.token_sha256, row.name, row.size, row.sha256, row.received, row.state,
                      row.error, row.session_id, row.kind, row.format, row.frames_total, row.frames_fed,
                      row.updated_at)  # fmt: skip


def create_upload(
    db: Database, name: str, size: int, sha256: str | None, client: str, limits: UploadLimits
) -> tuple[str, str]:
    """A new upload: (id, token). At most ``max_open_per_client`` still receiving per client (QuotaError 429);
    uploads untouched for ``abandoned_s`` (not feeding) are deleted first."""
    uid, token, now = uuid.uuid4().hex, secrets.token_urlsafe(32), time.time()
    with db.session() as s:
        # Abandoned uploads (a tab closed for good) give their bytes back; finished ones only their record.
        idle = (UploadRow.state.in_((RECEIVING, DONE, FAILED)), UploadRow.updated_at < now - limits.abandoned_s)
        gone = list(s.scalars(select(UploadRow.id).where(*idle).limit(100)))
        if gone:
            s.execute(delete(UploadChunkRow).where(UploadChunkRow.upload_id.in_(gone)))
            s.execute(delete(UploadRow).where(UploadRow.id.in_(gone)))
        open_now = s.scalar(select(func.count()).select_from(UploadRow)
                            .where(UploadRow.client == client[:64], UploadRow.state == RECEIVING)) or 0  # fmt: skip
        if open_now >= limits.max_open_per_client:
            raise store.QuotaError(f"{client} has {open_now} uploads still receiving, the limit; finish or delete"
                                   " one first", 429, "uploads")  # fmt: skip
        s.add(UploadRow(id=uid, token_sha256=store.hash_token(token), name=name, size=size, sha256=sha256,
                        received=0, state=RECEIVING, created_at=now, updated_at=now, client=client[:64],
                        frames_total=0, frames_fed=0))  # fmt: skip
    return uid, token


def get_upload(db: Database, uid: str) -> UploadInfo | None:
    with db.read() as s:
        row = s.get(UploadRow, uid)
        return None if row is None else _info(row)


def put_chunk(db: Database, uid: str, offset: int, data: bytes) -> UploadInfo:
    """Store the bytes at ``offset`` if it is the next one expected; UploadError 409 otherwise (the body says
    which offset is expected), 413 past the declared size."""
    with db.session() as s:
        row = s.get(UploadRow, uid)
        if row is None:
            raise UploadError(f"upload {uid} does not exist", 404, "id")
        if row.state != RECEIVING:
            raise UploadError(f"upload {uid} is {row.state}, not receiving: every byte was received", 409, "offset")
        if offset != row.received:
            raise UploadError(f"offset {offset} is not the next byte of upload {uid}: {row.received} of {row.size}"
                              f" bytes were received; send from offset {row.received}", 409, "offset")  # fmt: skip
        if offset + len(data) > row.size:
            raise UploadError(f"the chunk ends at byte {offset + len(data)}, past the {row.size} bytes declared",
                              413, "size")  # fmt: skip
        if not data:
            raise UploadError("the chunk is empty", 422, "body")
        s.add(UploadChunkRow(upload_id=uid, offset=offset, data=data))
        # Conditional on the offset read: two requests racing for the same offset cannot both advance it.
        done = s.execute(update(UploadRow).where(UploadRow.id == uid, UploadRow.received == offset)
                         .values(received=offset + len(data), updated_at=time.time()))  # fmt: skip
        if done.rowcount != 1:  # type: ignore[attr-defined]
            raise UploadError(f"offset {offset} of upload {uid} was written concurrently", 409, "offset")
        s.flush()
        s.refresh(row)
        return _info(row)


def join_chunks(db: Database, uid: str, target: Path) -> str:
    """Write the upload's chunks, in order, to ``target``; their sha256 hex digest."""
    digest = hashlib.sha256()
    offset = 0
    with open(target, "wb") as out:
        while True:
            with db.read() as s:
                row = s.execute(select(UploadChunkRow.data).where(
                    UploadChunkRow.upload_id == uid, UploadChunkRow.offset == offset)).first()  # fmt: skip
            if row is None:
                return digest.hexdigest()
            digest.update(row.data)
            out.write(row.data)
            offset += len(row.data)


def fail(db: Database, uid: str, message: str) -> None:
    """The upload refused or broken: its bytes deleted, the message kept for the page that asks."""
    with db.session() as s:
        s.execute(delete(UploadChunkRow).where(UploadChunkRow.upload_id == uid))
        s.execute(update(UploadRow).where(UploadRow.id == uid)
                  .values(state=FAILED, error=message[:2000], updated_at=time.time()))  # fmt: skip


def delete_upload(db: Database, uid: str) -> None:
    with db.session() as s:
        s.execute(delete(UploadChunkRow).where(UploadChunkRow.upload_id == uid))
        s.execute(delete(UploadRow).where(UploadRow.id == uid))


def claim(db: Database, uid: str, *, stale_s: float, state: str = FEEDING) -> bool:
    """Take over an upload in ``state`` untouched for ``stale_s`` seconds (one process wins): a feeder that went
    silent, or a complete upload whose server died before it opened the session."""
    now = time.time()
    with db.session() as s:
        stale = (UploadRow.id == uid, UploadRow.state == state, UploadRow.updated_at < now - stale_s)
        res = s.execute(update(UploadRow).where(*stale).values(updated_at=now))
    return bool(res.rowcount)  # type: ignore[attr-defined]


@dataclass
class Prepared:
    """An upload unpacked and read: the folder to delete when done, and the capture in it."""

    folder: Path
    capture: LoadedCapture


def prepare(db: Database, info: UploadInfo, limits: UploadLimits) -> Prepared:
    """Join, check, unpack and read the upload's capture; UploadError (4xx) naming what was wrong."""
    folder = Path(tempfile.mkdtemp(prefix="lidarslam-upload-"))
    try:
        archive = folder / "upload.bin"
        digest = join_chunks(db, info.id, archive)
        if info.sha256 is not None and digest != info.sha256:
            raise UploadError(f"the {info.size} bytes received hash to sha256 {digest}, not the {info.sha256}"
                              " declared: upload it again", 422, "sha256")  # fmt: skip
        files = folder / "files"
        files.mkdir()
        unpack(archive, info.name, files, limits)
        archive.unlink()
        root = capture_root(files)
        try:
            capture = load_capture(root)
        except UnknownCaptureError as err:
            logs = scan_logs_in(root)
            if len(logs) > 1:
                names = ", ".join(p.name for p in logs)
                raise UploadError(f"{info.name}: {len(logs)} 2D logs in one upload ({names}); upload one of them",
                                  422, "archive") from err  # fmt: skip
            if not logs:
                raise _no_capture(info.name, files, root, err) from err
            capture = load_capture(logs[0])  # a folder holding one 2D log beside other files (mit-csail/)
        except LidarSlamError as err:
            raise _no_capture(info.name, files, root, err) from err
        return Prepared(folder, capture)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise


def scan_logs_in(folder: Path) -> list[Path]:
    """The files directly in ``folder`` that a 2D scan reader claims (by suffix and content)."""
    from lidarslam.io.registry import detect_format

    if not folder.is_dir():
        return []
    found = []
    for path in sorted(folder.iterdir()):
        try:
            if path.is_file():
                detect_format(path)
                found.append(path)
        except (LidarSlamError, OSError):
            continue
    return found


def _no_capture(name: str, files: Path, root: Path, err: Exception) -> UploadError:
    """The 422 of an upload in which no reader found a capture, naming where it looked and what is there."""
    inside = root.relative_to(files).as_posix()
    where = name if inside == "." else f"{name}: {inside}"
    held = ", ".join(sorted(p.name + ("/" if p.is_dir() else "") for p in root.iterdir())[:12]) \
        if root.is_dir() else root.name  # fmt: skip
    message = str(err).replace(str(root), where).replace(str(files), name)
    return UploadError(f"{where}: no capture the readers know ({message}); it holds: {held}", 422, "archive")


def open_capture_session(db: Database, info: UploadInfo, capture: LoadedCapture, client: str, limits: Limits) -> str:
    """The session the upload's frames go to, under the upload's token; the upload is then 'feeding'."""
    from lidarslam.service.api.schemas import CreateSession
    from lidarslam.service.api.sessions import open_session

    params = dict(capture.params)
    if capture.kind == "depth" and capture.imu is not None:
        add_imu_params(params, capture.imu)
    params["name"] = Path(info.name).name[:200] or params.get("name", "")
    try:
        body = CreateSession(kind=capture.kind, **params)  # type: ignore[arg-type]
    except ValueError as err:
        raise UploadError(f"{info.name}: the capture's sensor parameters are refused: {err}", 422, "archive") from err
    sid, _ = open_session(db, body, client, limits, token_sha256=info.token_sha256)
    with db.session() as s:
        s.execute(update(UploadRow).where(UploadRow.id == info.id)
                  .values(state=FEEDING, session_id=sid, kind=capture.kind, format=capture.format,
                          frames_total=len(capture.frames), frames_fed=0, updated_at=time.time()))  # fmt: skip
    return sid


class Feeder:
    """Stores an upload's frames in order into its session, from ``frames_fed`` on, in a thread of its own."""

    def __init__(self, db: Database, writer: FrameWriter, uid: str, sid: str, prepared: Prepared,
                 start: int = 0) -> None:  # fmt: skip
        self.db, self.writer, self.uid, self.sid = db, writer, uid, sid
        self.prepared, self.start = prepared, start
        self.params = (store.get_session(db, sid) or _missing(sid)).params
        self.thread = threading.Thread(target=self.run, daemon=True, name=f"feed-{uid[:8]}")

    def run(self) -> None:
        try:
            self.feed()
        except Exception as err:  # the upload says why; the frames stored so far stay mapped
            log.warning("upload %s: feeding session %s stopped: %s", self.uid, self.sid, err)
            fail(self.db, self.uid, str(err))
        finally:
            shutil.rmtree(self.prepared.folder, ignore_errors=True)

    def feed(self) -> None:
        from lidarslam.service.client import ImuChunker

        capture = self.prepared.capture
        chunker = ImuChunker(capture.imu) if capture.kind == "depth" and capture.imu is not None else None
        window: deque[tuple[int, PendingFrame]] = deque()
        with contextlib.closing(read_ahead(capture.frames, READ_AHEAD)) as frames:
            fed = self._submit_all(frames, chunker, window)
        while window:
            fed = self._settle(window.popleft()) + 1
        self._record(fed, DONE)

    def _submit_all(self, frames: Iterator[Any], chunker: Any, window: deque[tuple[int, PendingFrame]]) -> int:
        """Hand the writer every frame from ``start`` on, in groups, at most ``IN_FLIGHT`` uncommitted (in
        ``window``); returns the frames fed (committed, in order) so far, recorded every ``HEARTBEAT_S``."""
        capture = self.prepared.capture
        group: list[tuple[int, PendingFrame]] = []
        fed, beat = self.start, time.monotonic()
        for seq, frame in enumerate(frames):
            chunk = chunker.next(float(frame.stamp)) if chunker is not None else None  # stateful: every frame
            if seq < self.start:
                continue
            upload = frame_upload(capture, seq, frame, chunk)
            if isinstance(upload, ScanUpload):
                check_scan_against_session(upload, self.params)
                encoding = SCAN_ENCODING
            else:
                check_depth_against_session(upload, self.params)
                encoding = DEPTH_ENCODING
            group.append((seq, self.writer.pending(self.sid, seq, upload.stamp, encoding, upload.encode())))
            if len(group) < GROUP_FRAMES:
                continue
            self._submit(group, window)
            group = []
            while window and (len(window) >= IN_FLIGHT or window[0][1].done.is_set()):
                fed = self._settle(window.popleft()) + 1
            if time.monotonic() - beat > HEARTBEAT_S:
                self._record(fed, FEEDING)
                beat = time.monotonic()
        self._submit(group, window)
        return fed

    def _submit(self, group: list[tuple[int, PendingFrame]], window: deque[tuple[int, PendingFrame]]) -> None:
        self.writer.submit_many([pending for _, pending in group])
        window.extend(group)

    @staticmethod
    def _settle(item: tuple[int, PendingFrame]) -> int:
        seq, pending = item
        pending.done.wait()
        if isinstance(pending.result, BaseException):
            raise UploadError(f"frame {seq}: {pending.result}")
        return seq

    def _record(self, fed: int, state: str) -> None:
        with self.db.session() as s:
            s.execute(update(UploadRow).where(UploadRow.id == self.uid)
                      .values(frames_fed=fed, state=state, updated_at=time.time()))  # fmt: skip
            if state == DONE:
                s.execute(delete(UploadChunkRow).where(UploadChunkRow.upload_id == self.uid))


def _missing(sid: str) -> Any:
    raise UploadError(f"session {sid} does not exist (deleted?)", 404, "session")


def resume_if_stale(db: Database, writer: FrameWriter, uid: str, limits: UploadLimits) -> bool:
    """Continue feeding an upload whose feeder stopped (a restarted server), from its ``frames_fed``."""
    if not claim(db, uid, stale_s=limits.stale_s):
        return False
    info = get_upload(db, uid)
    if info is None or info.session_id is None:
        return False
    try:
        prepared = prepare(db, info, limits)
        feeder = Feeder(db, writer, uid, info.session_id, prepared, start=info.frames_fed)
    except LidarSlamError as err:
        fail(db, uid, str(err))
        return False
    log.warning("upload %s: feeding session %s again from frame %d", uid, info.session_id, info.frames_fed)
    feeder.thread.start()
    return True


def stale_uploads(db: Database, stale_s: float) -> list[str]:
    """Uploads still feeding whose feeder has been silent for ``stale_s`` seconds."""
    with db.read() as s:
        return list(s.scalars(select(UploadRow.id).where(UploadRow.state == FEEDING,
                                                         UploadRow.updated_at < time.time() - stale_s)))  # fmt: skip
