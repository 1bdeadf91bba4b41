"""The checked reading and writing of a saved map's numpy archive, shared by the 2D and the 3D map files.

A map file (``slam2d/mapfile.py``'s map2d.npz, ``depth3d/mapfile.py``'s map3d.npz) is a plain ``.npz`` read with
``allow_pickle=False``: a 0-d unicode ``header`` array holding JSON ``{"format", "version", "config"}``, arrays
per keyframe and per edge, and ragged per-keyframe arrays concatenated with (K + 1,) offsets. Every fault is one
line naming the file, raised as the caller's error type (``SlamError`` for 2D, ``DepthError`` for depth).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import LidarSlamError

Arrays = dict[str, NDArray[Any]]
_KIND_NAMES = {"f": "floats", "i": "integers", "U": "text"}


def concatenate_ragged(parts: list[NDArray[Any]], width: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Ragged (n_k, width) arrays as one (sum n_k, width) float64 array and its (K + 1,) offsets."""
    offsets = np.zeros(len(parts) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(p) for p in parts])
    rows = [np.asarray(p, dtype=np.float64).reshape(-1, width) for p in parts]
    return (np.concatenate(rows) if rows else np.zeros((0, width))), offsets


def read_archive(path: Path, what: str, error: type[LidarSlamError]) -> Arrays:
    """Every array of the archive at ``path`` (a lidarslam ``what``), read now so that a damaged member shows here."""
    try:
        with path.open("rb") as f:
            magic = f.read(4)
        if not magic:
            raise error(f"{path}: empty file (truncated?)")
        if magic != b"PK\x03\x04":
            raise error(f"{path}: not a lidarslam {what} (not a numpy .npz archive)")
        with np.load(path, allow_pickle=False) as npz:
            return {name: npz[name] for name in npz.files}
    except error:
        raise
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise error(f"{path}: truncated or corrupt map file ({reason})") from err


def read_header(
    path: Path, arrays: Arrays, fmt: str, version: int, what: str, error: type[LidarSlamError]
) -> dict[str, Any]:
    """The JSON header, checked: format ``fmt``, the ``version`` this code reads, a ``config`` (not validated)."""
    raw = arrays.get("header")
    if raw is None or raw.dtype.kind != "U" or raw.shape != ():
        raise error(f"{path}: not a lidarslam {what} (no 'header' field)")
    try:
        header = json.loads(str(raw))
    except json.JSONDecodeError as err:
        raise error(f"{path}: malformed field 'header': not JSON ({err.msg} at char {err.pos})") from err
    if not isinstance(header, dict) or header.get("format") != fmt:
        raise error(f"{path}: not a lidarslam {what} (header 'format' is not {fmt!r})")
    found = header.get("version")
    if isinstance(found, bool) or not isinstance(found, int):
        raise error(f"{path}: malformed field 'version': expected an integer, got {found!r}")
    if found > version:
        raise error(f"{path}: map format version {found} is newer than this lidarslam reads ({version}): "
                    "update lidarslam")  # fmt: skip
    if found != version:
        raise error(f"{path}: unknown map format version {found} (this lidarslam reads {version})")
    if "config" not in header:
        raise error(f"{path}: missing field 'config' in the header")
    return header


def checked_field(path: Path, arrays: Arrays, name: str, shape: tuple[int | None, ...], kinds: str,
                  error: type[LidarSlamError]) -> NDArray[Any]:  # fmt: skip
    """The array ``name``, checked: its dtype kind in ``kinds`` ("f" float, "i" integer, "U" text) and its
    shape ``shape`` (None: any length); floats must be finite."""
    if name not in arrays:
        raise error(f"{path}: missing field {name!r}")
    a = arrays[name]
    want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    fits = a.ndim == len(shape) and all(s in (None, n) for s, n in zip(shape, a.shape, strict=True))
    if a.dtype.kind not in kinds or not fits:
        raise error(f"{path}: malformed field {name!r}: expected {_KIND_NAMES[kinds]} of shape {want}, "
                    f"got {a.dtype} of shape {a.shape}")  # fmt: skip
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise error(f"{path}: malformed field {name!r}: holds non-finite values")
    return a


def checked_offsets(path: Path, arrays: Arrays, name: str, n_keyframes: int, n_rows: int,
                    error: type[LidarSlamError]) -> list[int]:  # fmt: skip
    """The (K + 1,) offsets ``name`` of a ragged array of ``n_rows`` rows, checked: rising from 0 to n_rows."""
    offsets = checked_field(path, arrays, name, (n_keyframes + 1,), "i", error)
    if offsets[0] != 0 or offsets[-1] != n_rows or (np.diff(offsets) < 0).any():
        raise error(f"{path}: malformed field {name!r}: offsets must rise from 0 to {n_rows}")
    return [int(v) for v in offsets]
