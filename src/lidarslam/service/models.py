"""Database tables of the mapping service (SQLAlchemy 2 declarative).

- ``sessions``: one capture being mapped; ``next_seq`` is the first sequence number not yet processed.
- ``frames``: every acknowledged upload, unique on (session_id, seq): a re-sent frame is never stored twice.
- ``poses``: one row per processed frame (the pose, or the error that frame raised), unique on (session_id, seq);
  in a session localizing in a map also the frame's localization status, score and why not localized.
- ``checkpoints``: the pickled pipeline after frame ``seq``; written in the same transaction as that frame's pose.
- ``map_updates``: the live map's delta of one commit group of frames ``first_seq .. seq`` (JSON, see
  :mod:`lidarslam.service.live_map`), committed with their poses; a ``full`` row replaces every older one.
- ``leases``: which worker owns a session until when; claimed with ``FOR UPDATE SKIP LOCKED`` (PostgreSQL) or a
  conditional UPDATE (SQLite).
- ``session_maps``: the map a session was created in (``"map": SID``), its own copy taken at creation
  (:mod:`lidarslam.service.in_map`): the source session, the source's checkpoint seq, the mode and the map's bytes.
- ``uploads``: a capture archive uploaded in chunks (:mod:`lidarslam.service.uploads`): bytes received so far, then
  the session its frames are fed into and how far; ``upload_chunks`` its bytes, by offset, until it is mapped.
"""

from __future__ import annotations

from sqlalchemy import (
    BigInteger,
    Boolean,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column


class Base(DeclarativeBase):
    pass


def session_key(*, primary_key: bool = False, index: bool | None = None) -> Mapped[str]:
    """A row's session: deleting the session deletes the row (ON DELETE CASCADE)."""
    return mapped_column(
        String(32), ForeignKey("sessions.id", ondelete="CASCADE"), primary_key=primary_key, index=index
    )


class SessionRow(Base):
    __tablename__ = "sessions"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    token_sha256: Mapped[str] = mapped_column(String(64))
    params_json: Mapped[str] = mapped_column(Text)
    name: Mapped[str] = mapped_column(String(200), default="")
    created_at: Mapped[float] = mapped_column(Float)
    frames_received: Mapped[int] = mapped_column(Integer, default=0)
    next_seq: Mapped[int] = mapped_column(Integer, default=0)
    errors: Mapped[int] = mapped_column(Integer, default=0)
    last_error: Mapped[str | None] = mapped_column(Text, nullable=True)
    last_pose_json: Mapped[str | None] = mapped_column(Text, nullable=True)
    updated_at: Mapped[float] = mapped_column(Float)
    revoked: Mapped[bool] = mapped_column(Boolean, default=False)
    token_expires_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    client: Mapped[str | None] = mapped_column(String(64), nullable=True, index=True)  # who created it (quota)


class FrameRow(Base):
    __tablename__ = "frames"
    __table_args__ = (UniqueConstraint("session_id", "seq", name="uq_frames_session_seq"),)

    id: Mapped[int] = mapped_column(BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True)
    session_id: Mapped[str] = session_key(index=True)
    seq: Mapped[int] = mapped_column(Integer)
    stamp: Mapped[float] = mapped_column(Float)
    encoding: Mapped[str] = mapped_column(String(32))
    payload: Mapped[bytes] = mapped_column(LargeBinary)
    sha256: Mapped[str] = mapped_column(String(64))
    received_at: Mapped[float] = mapped_column(Float)


class PoseRow(Base):
    __tablename__ = "poses"

    session_id: Mapped[str] = session_key(primary_key=True)
    seq: Mapped[int] = mapped_column(Integer, primary_key=True)
    stamp: Mapped[float] = mapped_column(Float)
    # Row-major 4x4 T_world_sensor as JSON (16 numbers); NULL when the frame raised an error.
    pose_json: Mapped[str | None] = mapped_column(Text, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    processed_at: Mapped[float] = mapped_column(Float)
    worker: Mapped[str] = mapped_column(String(100))
    # Sessions in a map (localize): "global" | "tracked" | "lost" | "not localized", the fit's score, why not.
    localization: Mapped[str | None] = mapped_column(String(16), nullable=True)
    score: Mapped[float | None] = mapped_column(Float, nullable=True)
    reason: Mapped[str | None] = mapped_column(Text, nullable=True)


class CheckpointRow(Base):
    __tablename__ = "checkpoints"

    session_id: Mapped[str] = session_key(primary_key=True)
    seq: Mapped[int] = mapped_column(Integer)
    state: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[float] = mapped_column(Float)


class MapUpdateRow(Base):
    __tablename__ = "map_updates"

    session_id: Mapped[str] = session_key(primary_key=True)
    seq: Mapped[int] = mapped_column(Integer, primary_key=True)
    first_seq: Mapped[int] = mapped_column(Integer)
    full: Mapped[bool] = mapped_column(Boolean, default=False)
    payload: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[float] = mapped_column(Float)


class SessionMapRow(Base):
    __tablename__ = "session_maps"

    session_id: Mapped[str] = session_key(primary_key=True)
    map_session_id: Mapped[str] = mapped_column(String(32))  # no foreign key: the source may be deleted later
    map_seq: Mapped[int] = mapped_column(Integer)  # the source's checkpoint the map was taken from
    mode: Mapped[str] = mapped_column(String(16))  # "localize" | "extend"
    encoding: Mapped[str] = mapped_column(String(32))  # "map2d.npz"
    payload: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[float] = mapped_column(Float)


class LeaseRow(Base):
    __tablename__ = "leases"

    session_id: Mapped[str] = session_key(primary_key=True)
    owner: Mapped[str | None] = mapped_column(String(100), nullable=True)
    expires_at: Mapped[float] = mapped_column(Float, default=0.0)


class UploadRow(Base):
    __tablename__ = "uploads"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    token_sha256: Mapped[str] = mapped_column(String(64))  # also the session's, once there is one
    name: Mapped[str] = mapped_column(String(200))
    size: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    received: Mapped[int] = mapped_column(BigInteger, default=0)  # bytes: the next chunk's offset
    # receiving -> feeding -> done; failed (error says why) from either
    state: Mapped[str] = mapped_column(String(16))
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    session_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    kind: Mapped[str | None] = mapped_column(String(16), nullable=True)
    format: Mapped[str | None] = mapped_column(String(32), nullable=True)
    frames_total: Mapped[int] = mapped_column(Integer, default=0)
    frames_fed: Mapped[int] = mapped_column(Integer, default=0)  # frames 0 .. frames_fed-1 are stored
    created_at: Mapped[float] = mapped_column(Float)
    updated_at: Mapped[float] = mapped_column(Float)  # the feeder's heartbeat while feeding
    client: Mapped[str | None] = mapped_column(String(64), nullable=True, index=True)


class UploadChunkRow(Base):
    __tablename__ = "upload_chunks"

    upload_id: Mapped[str] = mapped_column(
        String(32), ForeignKey("uploads.id", ondelete="CASCADE"), primary_key=True
    )
    offset: Mapped[int] = mapped_column(BigInteger, primary_key=True)
    data: Mapped[bytes] = mapped_column(LargeBinary)
