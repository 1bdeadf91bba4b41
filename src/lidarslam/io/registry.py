"""One entry point for 2D scan files: pick the reader by suffix and by the file's content.

``read_scans(path)`` works for CARMEN logs (``.clf``, ``.log``, ``.gz``), ROS1 bags (``.bag``), ROS2 bags
(a folder with ``metadata.yaml``, ``.db3``, ``.mcap``), Hokuyo ``.dat`` and YDLIDAR ``.dat`` logs. The two
``.dat`` formats share a suffix, so the content decides (space-separated integers vs comma-separated
decimals). A file whose suffix no reader claims is sniffed by every reader. The readers are the table
:data:`lidarslam.io.readers.SCAN_READERS`.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from lidarslam.errors import ReaderError
from lidarslam.io.readers import SCAN_READERS, choose, read_head, suffix_of
from lidarslam.types import LaserScan


def detect_format(path: str | Path) -> str:
    """The name of the reader in :data:`SCAN_READERS` for this file: by suffix first, confirmed by content."""
    p = Path(path)
    if not p.exists():
        raise ReaderError(f"{p}: no such file or folder")
    head = read_head(p)
    if not p.is_dir() and not head:
        raise ReaderError(f"{p}: the file is empty")
    name, by_suffix = choose(SCAN_READERS, p, head)
    if name is not None:
        return name
    claimed = f"(suffix {suffix_of(p)!r} suggests {', '.join(by_suffix)}, but the content does not match)"
    raise ReaderError(f"{p}: unknown 2D scan format {claimed if by_suffix else ''}".rstrip())


def iter_scans(path: str | Path, *, format: str | None = None, **options: Any) -> Iterator[LaserScan]:
    """The scans of a 2D scan file, in order; ``format`` (a key of :data:`SCAN_READERS`) skips detection.

    options go to the reader (e.g. ``topic=`` for bags, ``range_max=`` for CARMEN logs).
    """
    p = Path(path)
    name = format or detect_format(p)
    if name not in SCAN_READERS:
        raise ReaderError(f"{p}: unknown reader {name!r}; known: {', '.join(SCAN_READERS)}")
    return SCAN_READERS[name].read(p, **options)


def read_scans(path: str | Path, *, format: str | None = None, **options: Any) -> list[LaserScan]:
    """:func:`iter_scans` as a list; raises :class:`ReaderError` when the file holds no scan."""
    scans = list(iter_scans(path, format=format, **options))
    if not scans:
        raise ReaderError(f"{path}: no scans")
    return scans
