"""``GET /api/v1/sessions/{id}/events``: server-sent events of new poses and live map changes as they commit."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import StreamingResponse
from sqlalchemy.exc import DBAPIError, OperationalError

from lidarslam.service import store
from lidarslam.service.api.access import Access
from lidarslam.service.api.notifier import EventNotifier, Subscription, stream_query
from lidarslam.service.api.schemas import clamp_seq
from lidarslam.service.db import Database
from lidarslam.service.live_map import MapSnapshot
from lidarslam.service.settings import Limits

EVENT_POLL_S = 0.02  # the notifier looks for new results this often (part of the live map's age)
KEEP_ALIVE_S = 10.0
COMPACT_MIN_UPDATES = 32  # a client this many map updates behind gets them folded into one (MapSnapshot)
_PAGE = 500
DELETED_CHECK_S = 2.0  # without a notifier, a stream looks this often whether its session was deleted


def events_router(db: Database, access: Access, limits: Limits) -> APIRouter:
    router = APIRouter(prefix="/api/v1/sessions/{sid}", tags=["results"])
    notifier = EventNotifier(db, poll_s=EVENT_POLL_S, max_per_session=limits.max_streams_per_session,
                             max_per_client=limits.max_streams_per_client)  # fmt: skip
    router.notifier = notifier  # type: ignore[attr-defined]

    @router.get("/events")
    async def events(
        sid: str,
        request: Request,
        after: int = -1,
        max_s: float = 0.0,
        map_after: int | None = None,
        follow: bool = True,
    ) -> StreamingResponse:
        """Server-sent events: ``status``, ``pose`` (seq, stamp, pose or error), ``mapdelta`` (the live map's
        change), ``map`` (a new checkpoint), ``deleted``."""
        await access.authorize(request, sid)
        last_event = request.headers.get("last-event-id")
        if last_event is not None and last_event.isdigit():
            after = int(last_event)
        after = clamp_seq(after)
        map_after = after if map_after is None else clamp_seq(map_after)
        sub = notifier.subscribe(sid, request.client.host if request.client else "unknown")
        stream = event_stream(db, sid, request, after, max_s, map_after=map_after, follow=follow, sub=sub)
        return SubscribedStream(
            sub,
            stream,
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    return router


class SubscribedStream(StreamingResponse):
    """A stream that gives its notifier place back however it ends (finished, client gone, cancelled)."""

    def __init__(self, sub: Subscription, content: AsyncIterator[bytes], **kwargs: Any) -> None:
        super().__init__(content, **kwargs)
        self.sub = sub

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            self.sub.close()


async def event_stream(
    db: Database,
    sid: str,
    request: Request,
    after: int,
    max_s: float,
    *,
    map_after: int,
    follow: bool = True,
    sub: Subscription | None = None,
) -> AsyncIterator[bytes]:
    """``status`` once, then as they are committed: ``pose`` per frame after ``after``, ``mapdelta`` per commit
    group after ``map_after`` (the live map's change, see :mod:`lidarslam.service.live_map`; one folded
    ``mapdelta`` for a client :data:`COMPACT_MIN_UPDATES` or more behind), ``map`` per new
    checkpoint (downloads changed). ``follow=False`` ends the stream once everything committed so far was sent
    (a client's catch-up request). With ``sub`` (the notifier's), a stream that has sent everything queries the
    database only when the notifier wakes it (its session changed or is gone): an idle stream costs no query at
    all, only a keep-alive comment every :data:`KEEP_ALIVE_S`; without, it polls every :data:`EVENT_POLL_S`."""
    start = last_beat = last_check = time.monotonic()
    cursor = StreamCursor(after, map_after)
    due = True  # query the database on this pass: the first one, after a wake-up, while pages keep coming
    try:
        status = await (sub.notifier.status(sid) if sub is not None else stream_query(store.session_status, db, sid))
        yield sse("status", json.dumps(status))
        while True:
            if await request.is_disconnected() or (max_s > 0 and time.monotonic() - start > max_s):
                return
            more = False
            if due:
                if sub is not None:
                    sub.changed.clear()  # before the query: a change committed during it wakes the next wait
                try:
                    events, more = await _next_events(db, sid, cursor, sub)
                except (OperationalError, DBAPIError):
                    yield b": database unavailable, retrying\n\n"
                    await asyncio.sleep(1.0)
                    continue
                for event in events:
                    yield event
                if not more and not follow:
                    return
                if not more and _deletion_check_due(sub, last_check):
                    last_check = time.monotonic()
                    if await stream_query(store.get_session, db, sid) is None:
                        yield sse("deleted", json.dumps({"id": sid}))
                        return
            if time.monotonic() - last_beat > KEEP_ALIVE_S:
                last_beat = time.monotonic()
                yield b": keep-alive\n\n"
            if not more:
                due = await _wait(sub, max_s, start, last_beat)
    finally:
        if sub is not None:
            sub.close()


@dataclass
class StreamCursor:
    """What a stream has sent so far: the seq of its last pose, of its last map update, its checkpoint's."""

    after: int
    map_after: int
    checkpoint: int | None = None


async def _next_events(
    db: Database, sid: str, cursor: StreamCursor, sub: Subscription | None = None
) -> tuple[list[bytes], bool]:
    """The events committed after ``cursor`` (one thread hop), the cursor moved past them; and whether there were
    poses or map updates (a full page may have more behind it). With ``sub``, the session's version read before
    the events is handed to the notifier (:meth:`EventNotifier.saw`): its first poll of the session then wakes the
    stream only if something was committed since, not every stream for a second query."""
    version, (rows, deltas, ckpt) = await stream_query(_versioned_poll, db, sid, cursor.after, cursor.map_after,
                                                       sub is not None)  # fmt: skip
    if sub is not None:
        sub.notifier.saw(sid, version)
    events = []
    for row in rows:
        cursor.after = row["seq"]
        events.append(sse("pose", json.dumps(row), event_id=row["seq"]))
    for seq, body in deltas:
        cursor.map_after = seq
        events.append(b"event: mapdelta\ndata: " + body + b"\n\n")
    if ckpt is not None and ckpt != cursor.checkpoint:
        cursor.checkpoint = ckpt
        events.append(sse("map", json.dumps({"checkpoint_seq": ckpt})))
    return events, bool(rows or deltas)


def _versioned_poll(
    db: Database, sid: str, after: int, map_after: int, with_version: bool
) -> tuple[Any, tuple[list[dict[str, Any]], list[tuple[int, bytes]], int | None]]:
    """The session's version (:func:`store.session_versions`; None without ``with_version`` or when it is gone),
    read BEFORE its events, so that the events hold at least everything up to that version; then the events."""
    version = store.session_versions(db, [sid]).get(sid) if with_version else None
    return version, _poll_events(db, sid, after, map_after)


def _deletion_check_due(sub: Subscription | None, last_check: float) -> bool:
    """Whether a stream that found nothing new should look whether its session still exists: when the notifier
    saw it gone; without a notifier, every :data:`DELETED_CHECK_S`."""
    if sub is not None:
        return sub.gone
    return time.monotonic() - last_check > DELETED_CHECK_S


async def _wait(sub: Subscription | None, max_s: float, start: float, last_beat: float) -> bool:
    """Whether the stream should query again: True when the notifier woke it (its session changed or is gone),
    False when its keep-alive or its ``max_s`` came due first; without a notifier, True after one poll interval."""
    if sub is None:
        await asyncio.sleep(EVENT_POLL_S)
        return True
    timeout = max(0.0, last_beat + KEEP_ALIVE_S - time.monotonic()) + EVENT_POLL_S
    if max_s > 0:
        timeout = min(timeout, max(0.0, max_s - (time.monotonic() - start)) + EVENT_POLL_S)
    try:
        await asyncio.wait_for(sub.changed.wait(), timeout)
    except TimeoutError:
        return False
    return True


def _poll_events(
    db: Database, sid: str, after: int, map_after: int
) -> tuple[list[dict[str, Any]], list[tuple[int, bytes]], int | None]:
    """One poll of the event stream (one thread hop): poses, live map deltas, the checkpoint seq. A client
    :data:`COMPACT_MIN_UPDATES` or more map updates behind gets them as one (:func:`compacted_updates`)."""
    poses = store.poses_after(db, sid, after, 500)
    deltas = store.map_updates_after(db, sid, map_after, COMPACT_MIN_UPDATES)
    if len(deltas) >= COMPACT_MIN_UPDATES:
        deltas = compacted_updates(db, sid, map_after)
    return poses, deltas, store.checkpoint_seq(db, sid)


def compacted_updates(db: Database, sid: str, map_after: int) -> list[tuple[int, bytes]]:
    """Every stored map update after ``map_after`` folded into one body (seq of the newest one it covers): a
    ``full`` one when the client holds no map (``map_after`` < 0) or a full update is among them (older rows are
    deleted when one is written, so a late client's backlog starts with it), else one delta. Read in pages; a
    full update committed meanwhile deletes the older rows and is folded like any other (it resets the fold)."""
    snapshot = MapSnapshot(full=map_after < 0)
    cursor = map_after
    while True:
        page = store.map_updates_after(db, sid, cursor, _PAGE)
        for seq, payload in page:
            snapshot.add(payload)
            cursor = seq
        if len(page) < _PAGE:
            break
    if snapshot.count == 0:
        return []
    poses: list[tuple[int, list[float]]] = []
    if snapshot.full:
        after = -1
        while after < snapshot.seq:
            rows = store.poses_after(db, sid, after, 5000)
            poses += [(r["seq"], r["pose"]) for r in rows if r["pose"] is not None]
            if len(rows) < 5000:
                break
            after = rows[-1]["seq"]
    return [(snapshot.seq, snapshot.to_json(poses))]


def sse(event: str, data: str, event_id: int | None = None) -> bytes:
    """One server-sent event (``id`` lets a reconnecting client resume with ``Last-Event-ID``)."""
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}event: {event}\ndata: {data}\n\n".encode()
