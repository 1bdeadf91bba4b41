"""Reading the LOG argument of ``match``, ``bench match``, ``slam2d`` and ``replay``: a folder that is not itself a
log (a ROS2 bag folder is) gets an error naming the logs inside it, so the user can pick one."""

from __future__ import annotations

from pathlib import Path

from lidarslam.errors import ReaderError
from lidarslam.scan2d import LaserScan

MAX_LISTED = 8  # names in the message; the rest are counted


def read_log(path: Path) -> list[LaserScan]:
    """Every scan of a 2D log by the reader registry; a ReaderError naming the file, or for a folder that is
    no log the logs it holds."""
    if not path.exists():
        raise ReaderError(f"{path}: no such file or folder")
    from lidarslam.io.registry import read_scans

    try:
        return list(read_scans(path))
    except ReaderError as err:
        if path.is_dir():
            raise ReaderError(folder_message(path, depth=False)) from err
        raise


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
