"""Shared pieces of the 2D scan readers: opening (gzip-aware), numeric fields with their location."""

from __future__ import annotations

import gzip
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ReaderError

GZIP_MAGIC = b"\x1f\x8b"


def open_text(path: Path) -> IO[str]:
    """The file as text (latin-1 never fails to decode), transparently gunzipped."""
    try:
        with path.open("rb") as raw:
            magic = raw.read(2)
        if magic == GZIP_MAGIC:
            return gzip.open(path, "rt", encoding="latin-1")
        return path.open("r", encoding="latin-1")
    except OSError as err:
        raise ReaderError(f"{path}: cannot open: {err}") from err


def numbered_lines(path: Path) -> Iterator[tuple[int, str]]:
    """``(line_number, line)`` from 1, turning a truncated or corrupt gzip stream into a :class:`ReaderError`."""
    lineno = 0
    try:
        with open_text(path) as fh:
            for lineno, line in enumerate(fh, start=1):
                yield lineno, line
    except (EOFError, zlib.error, gzip.BadGzipFile) as err:
        raise ReaderError(f"{path}: line {lineno + 1}: compressed data truncated or corrupt ({err})") from err
    except OSError as err:
        raise ReaderError(f"{path}: line {lineno + 1}: read failed ({err})") from err


def floats(tokens: Sequence[str], path: Path, lineno: int, what: str, first_field: int = 0) -> NDArray[np.float64]:
    """Tokens as float64, or a :class:`ReaderError` naming the file, line and field (0-based in the line)."""
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        for k, tok in enumerate(tokens):
            try:
                float(tok)
            except ValueError:
                raise ReaderError(
                    f"{path}: line {lineno}: {what} field {first_field + k} is {tok!r}, not a number"
                ) from None
        raise


def number(token: str, path: Path, lineno: int, what: str) -> float:
    try:
        return float(token)
    except ValueError:
        raise ReaderError(f"{path}: line {lineno}: {what} is {token!r}, not a number") from None


def integer(token: str, path: Path, lineno: int, what: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise ReaderError(f"{path}: line {lineno}: {what} is {token!r}, not an integer") from None
