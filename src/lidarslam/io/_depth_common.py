"""Shared helpers of the depth readers: images, CSV tables, pose lists, paths a capture names (one place for the
error messages)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ReaderError


def read_png(path: Path, *, what: str) -> NDArray[np.generic]:
    """A PNG image as an array; a missing or broken file raises ReaderError naming it."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            return np.asarray(img)
    except FileNotFoundError as err:
        raise ReaderError(f"{path}: {what} image is missing") from err
    except (OSError, UnidentifiedImageError, ValueError, Image.DecompressionBombError) as err:
        raise ReaderError(f"{path}: cannot read {what} image: {err}") from err


def read_depth_png_mm(path: Path, *, invalid: tuple[int, ...] = (0,)) -> NDArray[np.float32]:
    """A uint16 millimetre depth PNG as float32 metres; the ``invalid`` codes become 0."""
    raw = read_png(path, what="depth")
    if raw.ndim != 2 or raw.dtype not in (np.uint16, np.int32, np.uint8):
        raise ReaderError(f"{path}: depth must be a single-channel 16-bit PNG, got shape {raw.shape} dtype {raw.dtype}")
    depth = raw.astype(np.float32) / 1000.0
    for code in invalid:
        depth[raw == code] = 0.0
    return depth


def read_numeric_csv(path: Path, *, columns: int, header: bool = True) -> NDArray[np.float64]:
    """Rows of a comma separated table of numbers: (N, columns) float64, errors name file and line."""
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError as err:
        raise ReaderError(f"{path}: file is missing") from err
    except (OSError, UnicodeDecodeError) as err:
        raise ReaderError(f"{path}: cannot read: {err}") from err
    rows: list[list[float]] = []
    for lineno, line in enumerate(lines, start=1):
        if (header and lineno == 1) or not line.strip():
            continue
        fields = [f for f in line.replace(",", " ").split() if f]
        if len(fields) != columns:
            raise ReaderError(f"{path}:{lineno}: expected {columns} fields, got {len(fields)}")
        try:
            rows.append([float(f) for f in fields])
        except ValueError as err:
            raise ReaderError(f"{path}:{lineno}: non-numeric field: {err}") from err
    if not rows:
        raise ReaderError(f"{path}: no data rows")
    table = np.array(rows, dtype=np.float64)
    if not np.all(np.isfinite(table)):
        bad = int(np.nonzero(~np.all(np.isfinite(table), axis=1))[0][0])
        raise ReaderError(f"{path}: NaN or inf in data row {bad + 1}")
    return table


def read_matrix_txt(path: Path, shape: tuple[int, int]) -> NDArray[np.float64]:
    """A whitespace/comma separated matrix of a fixed shape."""
    try:
        values = path.read_text().replace(",", " ").split()
    except FileNotFoundError as err:
        raise ReaderError(f"{path}: file is missing") from err
    except (OSError, UnicodeDecodeError) as err:
        raise ReaderError(f"{path}: cannot read: {err}") from err
    try:
        numbers = np.array([float(v) for v in values], dtype=np.float64)
    except ValueError as err:
        raise ReaderError(f"{path}: non-numeric entry: {err}") from err
    if numbers.size != shape[0] * shape[1]:
        raise ReaderError(f"{path}: expected a {shape[0]}x{shape[1]} matrix, got {numbers.size} numbers")
    if not np.all(np.isfinite(numbers)):
        raise ReaderError(f"{path}: NaN or inf in matrix")
    return numbers.reshape(shape)


def path_inside(root: Path, rel: str, key: str, where: str, index: int) -> Path:
    """``root / rel`` when it stays inside the capture folder (symlinks resolved); else ReaderError naming the frame."""
    base = root.resolve()
    try:
        target = (base / rel).resolve()
    except (OSError, ValueError) as err:  # ValueError: an embedded NUL byte
        raise ReaderError(f"{where}: frame {index}: '{key}' {rel!r} is not a usable path: {err}") from err
    if not target.is_relative_to(base):
        raise ReaderError(f"{where}: frame {index}: '{key}' {rel!r} points outside the capture folder {base}")
    return target
