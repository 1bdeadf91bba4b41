"""Service settings: one frozen dataclass, filled from arguments or ``LIDARSLAM_*`` environment variables."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TypeVar

from lidarslam.errors import ConfigError

Number = TypeVar("Number", int, float)
DEFAULT_DB_URL = "sqlite:///lidarslam.db"


def _env_number(name: str, default: Number, parse: Callable[[str], Number], what: str) -> Number:
    """The environment variable ``name`` parsed by ``parse``, or ``default`` when it is unset or empty."""
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        return parse(raw)
    except ValueError as err:
        raise ConfigError(f"environment variable {name}={raw!r} is not {what}") from err


def _env_int(name: str, default: int) -> int:
    return _env_number(name, default, int, "an integer")


def _env_float(name: str, default: float) -> float:
    return _env_number(name, default, float, "a number")


@dataclass(frozen=True)
class Limits:
    """Request limits: anything beyond them is refused with a 4xx JSON error."""

    max_body_bytes: int = 16 * 1024 * 1024
    max_image_pixels: int = 4_000_000
    max_beams: int = 100_000
    max_seq: int = 2**31 - 1
    # The bytes a JSON body may take a value: a float64's longest text is 24 characters ("-2.2250738585072014e-308"),
    # with ", " and an indentation of 8 a pretty-printed one 34; a JSON body longer than max_json_values values of
    # this width cannot be a valid scan and is refused from its Content-Length, unread.
    json_value_bytes: int = 40
    # Uploads per session (token bucket): sustained rate and burst.
    upload_rate_per_s: float = 500.0
    upload_burst: int = 1000
    # Other requests per client address (session creation, listing, downloads).
    request_rate_per_s: float = 200.0
    request_burst: int = 400
    max_sessions: int = 10_000
    # Sessions one client address may hold; once it (or max_sessions) is reached, sessions idle this long expire.
    max_sessions_per_client: int = 200
    session_idle_s: float = 7 * 86400.0
    # A request body that stops arriving for body_idle_s, or is not whole after body_timeout_s, is cut (408).
    body_idle_s: float = 10.0
    body_timeout_s: float = 60.0
    # Event streams (SSE) open at once: per session, per client address.
    max_streams_per_session: int = 16
    max_streams_per_client: int = 32

    @property
    def max_json_values(self) -> int:
        """The values a JSON scan may hold: its ranges and angles, and 64 for the rest (seq, stamp, odom, keys)."""
        return 2 * self.max_beams + 64

    @property
    def max_json_body_bytes(self) -> int:
        """The largest JSON body (any route): max_json_values values of json_value_bytes (8 002 560 bytes by
        default), and at most max_body_bytes."""
        return min(self.max_body_bytes, self.max_json_values * self.json_value_bytes)


@dataclass(frozen=True)
class UploadLimits:
    """Capture archives uploaded from the viewer (:mod:`lidarslam.service.uploads`): beyond these, a 4xx JSON error
    naming the entry, and nothing of the archive kept."""

    max_archive_bytes: int = 2 * 1024**3
    chunk_bytes: int = 4 * 1024 * 1024  # what a client is told to send per PUT (at most max_body_bytes)
    max_unpacked_bytes: int = 8 * 1024**3  # the entries' sizes added up
    max_entries: int = 100_000  # a million tiny files is refused before one is written
    # An entry inflating more than this many times (and past 1 MiB) is a zip bomb; PNG, JPEG and CSV stay under 20.
    max_ratio: float = 200.0
    max_open_per_client: int = 8  # uploads still receiving, per client address
    stale_s: float = 15.0  # a feeder silent this long is taken over (a restarted server resumes its uploads)
    abandoned_s: float = 86400.0  # an upload receiving nothing this long is deleted (when a new one is created)


@dataclass(frozen=True)
class Settings:
    """Everything the app and the worker need; ``admin_token`` None disables the admin endpoints."""

    db_url: str = DEFAULT_DB_URL
    admin_token: str | None = None
    limits: Limits = field(default_factory=Limits)
    uploads: UploadLimits = field(default_factory=UploadLimits)
    # Worker: lease length, checkpoint cadence (frames and seconds), poll interval when idle.
    lease_s: float = 30.0
    checkpoint_every: int = 10
    checkpoint_interval_s: float = 1.0
    poll_s: float = 0.02
    # A frame still being mapped after this many seconds is stopped and recorded as failed (0: no budget); well
    # under lease_s, so a frame never outlives its lease. The costliest config within the bounds: 2.4 s a 2D frame.
    frame_budget_s: float = 10.0
    # Where the viewer's three.js lives (the npm step installs it at the repo root).
    node_modules: Path | None = None
    run_migrations: bool = True

    @staticmethod
    def from_env(**overrides: object) -> Settings:
        """Settings from ``LIDARSLAM_DB``, ``LIDARSLAM_ADMIN_TOKEN``, ``LIDARSLAM_MAX_*``, plus overrides."""
        limits = Limits(
            max_body_bytes=_env_int("LIDARSLAM_MAX_BODY_BYTES", Limits.max_body_bytes),
            max_image_pixels=_env_int("LIDARSLAM_MAX_IMAGE_PIXELS", Limits.max_image_pixels),
            upload_rate_per_s=_env_float("LIDARSLAM_UPLOAD_RATE", Limits.upload_rate_per_s),
            request_rate_per_s=_env_float("LIDARSLAM_REQUEST_RATE", Limits.request_rate_per_s),
            max_sessions_per_client=_env_int("LIDARSLAM_MAX_SESSIONS_PER_CLIENT", Limits.max_sessions_per_client),
            session_idle_s=_env_float("LIDARSLAM_SESSION_IDLE_S", Limits.session_idle_s),
            body_idle_s=_env_float("LIDARSLAM_BODY_IDLE_S", Limits.body_idle_s),
            body_timeout_s=_env_float("LIDARSLAM_BODY_TIMEOUT_S", Limits.body_timeout_s),
        )
        settings = Settings(
            db_url=os.environ.get("LIDARSLAM_DB") or DEFAULT_DB_URL,
            admin_token=os.environ.get("LIDARSLAM_ADMIN_TOKEN") or read_secret_file("LIDARSLAM_ADMIN_TOKEN_FILE"),
            limits=limits,
            frame_budget_s=_env_float("LIDARSLAM_FRAME_BUDGET_S", Settings.frame_budget_s),
        )
        clean = {k: v for k, v in overrides.items() if v is not None}
        return replace(settings, **clean)  # type: ignore[arg-type]


def read_secret_file(variable: str) -> str | None:
    """The secret in the file named by the environment variable ``variable`` (its first line), or None when unset.
    The file must not be readable by group or others (chmod 600): ConfigError otherwise, naming it."""
    name = os.environ.get(variable)
    if not name:
        return None
    path = Path(name)
    try:
        mode = path.stat().st_mode
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{variable}={name}: cannot read the secret: {err}") from err
    if mode & 0o077:
        raise ConfigError(f"{variable}={name} is readable by others (mode {mode & 0o777:o}); chmod 600 it")
    secret = text.strip().splitlines()[0].strip() if text.strip() else ""
    if not secret:
        raise ConfigError(f"{variable}={name} is empty")
    return secret


def find_node_modules(start: Path | None = None) -> Path | None:
    """The ``node_modules`` folder holding three.js: beside the repo's package.json, or None."""
    candidates: list[Path] = []
    if start is not None:
        candidates.append(start)
    env = os.environ.get("LIDARSLAM_NODE_MODULES")
    if env:
        candidates.append(Path(env))
    here = Path(__file__).resolve()
    candidates += [p / "node_modules" for p in here.parents]
    candidates.append(Path.cwd() / "node_modules")
    for path in candidates:
        if (path / "three" / "build" / "three.module.js").is_file():
            return path
    return None
