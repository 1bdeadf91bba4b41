"""Reading the LOG argument of ``match``, ``bench match``, ``slam2d`` and ``replay`` (and map3d's CAPTURE): a folder
that is not itself a log (a ROS2 bag folder is) or a capture gets an error naming the ones inside it, so the user can
pick one."""

from __future__ import annotations

import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lidarslam.errors import ReaderError

if TYPE_CHECKING:
    from lidarslam.types import LaserScan

MAX_LISTED = 8  # names in the message; the rest are counted


def read_log(path: Path, warn: Callable[[str], None] | None = None) -> list[LaserScan]:
    """Every scan of a 2D log by the reader registry; a ReaderError naming the file, or for a folder that is
    no log the logs it holds. What the reader reads past (a :class:`~lidarslam.io.ReaderWarning`, such as a
    last line cut mid-record) goes to ``warn``, by default one ``warning:`` line on stderr each."""
    if not path.exists():
        raise ReaderError(f"{path}: no such file or folder")
    from lidarslam.io import ReaderWarning
    from lidarslam.io.registry import read_scans

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ReaderWarning)
            scans = list(read_scans(path))
        for w in caught:
            if issubclass(w.category, ReaderWarning):
                (warn or _print_warning)(str(w.message))
            else:  # not ours to report: as if never caught
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno, source=w.source)
        return scans
    except ReaderError as err:
        if path.is_dir():
            raise ReaderError(folder_message(path, depth=False)) from err
        raise


def _print_warning(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def folder_message(path: Path, *, depth: bool) -> str:
    """``path`` is a folder but no log (``depth``: nor a depth capture): what it holds that is one."""
    found = logs_in(path, depth=depth)
    what = "a 2D log or a depth capture" if depth else "a 2D log"
    if not found:
        kinds = "2D log (CARMEN .clf/.log, ROS bag, Hokuyo/YDLIDAR .dat)" + (" or depth capture" if depth else "")
        return f"{path} is a folder, not {what}, and holds no {kinds}"
    if len(found) == 1:
        return f"{path} is a folder, not {what}; the one in it is {found[0].name}: give {found[0]}"
    names = ", ".join(p.name + ("/" if p.is_dir() else "") for p in found[:MAX_LISTED])
    more = f" and {len(found) - MAX_LISTED} more" if len(found) > MAX_LISTED else ""
    return f"{path} is a folder, not {what}; the ones in it: {names}{more}; give one, e.g. {found[0]}"


def logs_in(folder: Path, *, depth: bool = False) -> list[Path]:
    """The entries of ``folder`` a 2D reader (``depth``: or the depth capture reader) recognises, by name."""
    from lidarslam.io.registry import detect_format

    found = []
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):
            continue
        try:
            detect_format(entry)
        except (ReaderError, OSError):
            if not (depth and entry.is_dir() and _is_depth_capture(entry)):
                continue
        found.append(entry)
    return found


def _is_depth_capture(path: Path) -> bool:
    from lidarslam.io.depth_registry import detect_format

    try:
        detect_format(path)
    except Exception:  # any reader's refusal: not a capture
        return False
    return True


def read_capture_or_name_inside(path: Path) -> Any:
    """:func:`lidarslam.io.depth_registry.read_capture`; for a folder that is no capture, its error names the
    captures inside it (a folder of exports, as ../shared/data/depth)."""
    from lidarslam.io.depth_registry import read_capture

    try:
        return read_capture(path)
    except ReaderError as err:
        inside = [p for p in sorted(path.iterdir()) if p.is_dir() and _is_depth_capture(p)] if path.is_dir() else []
        if not inside:
            raise
        names = ", ".join(p.name + "/" for p in inside[:MAX_LISTED])
        more = f" and {len(inside) - MAX_LISTED} more" if len(inside) > MAX_LISTED else ""
        raise ReaderError(f"{path} is a folder of depth captures, not one: {names}{more}; give one, "
                          f"e.g. {inside[0]}") from err  # fmt: skip
