"""Every reader of recordings, in one place and one shape: the 2D scan formats and the depth capture formats.

A :class:`Reader` is a format's name, the file name suffixes it claims, how it recognises a file (``sniff``:
the path and the file's first bytes) and how it reads one. :func:`choose` is the one detection rule: the
readers that claim the path's suffix are asked first, then the others, each group in table order; the first
that recognises the file wins. The entry points sit on top: :mod:`lidarslam.io.registry` (``read_scans``)
and :mod:`lidarslam.io.depth_registry` (``read_capture``).

The depth capture readers claim no suffix (a capture is a folder, or a bag whose suffix a 2D log shares), so
they are asked in table order, by content alone.
"""

from __future__ import annotations

import gzip
import zlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, TypeVar

from lidarslam.io._scan_common import GZIP_MAGIC
from lidarslam.io.arkit_raw import is_arkit_raw, read_arkit_raw
from lidarslam.io.carmen import iter_carmen, sniff_carmen
from lidarslam.io.hokuyo_dat import iter_hokuyo_dat, sniff_hokuyo_dat
from lidarslam.io.rosbag.bags import sniff_rosbag
from lidarslam.io.rosbag.depth import is_depth_rosbag, read_depth_rosbag
from lidarslam.io.rosbag.scans import iter_rosbag
from lidarslam.io.scanner3d import is_scanner3d, read_scanner3d
from lidarslam.io.sevenscenes import is_sevenscenes, read_sevenscenes
from lidarslam.io.stray import is_stray, read_stray
from lidarslam.io.tum_rgbd import is_tum_rgbd, read_tum_rgbd
from lidarslam.io.ydlidar_dat import iter_ydlidar_dat, sniff_ydlidar_dat
from lidarslam.types import LaserScan
from lidarslam.types.depth import Capture

T = TypeVar("T")


@dataclass(frozen=True)
class Reader(Generic[T]):
    """One format: ``name`` (its key in the table), ``suffixes`` it claims (lower case, with the dot; "" for
    a folder), ``sniff(path, head)`` true when the file looks like this format, ``read(path, **options)``."""

    name: str
    suffixes: tuple[str, ...]
    sniff: Callable[[Path, bytes], bool]
    read: Callable[..., T]


def _table(*readers: Reader[T]) -> dict[str, Reader[T]]:
    return {r.name: r for r in readers}


#: 2D scan logs; ``read`` yields the scans in order and raises ReaderError naming file and line on bad input.
SCAN_READERS: dict[str, Reader[Iterator[LaserScan]]] = _table(
    Reader("carmen", (".clf", ".log", ".gz", ".txt"), lambda p, h: sniff_carmen(h), iter_carmen),
    Reader("rosbag1", (".bag",), lambda p, h: sniff_rosbag(p, h) == "ros1", iter_rosbag),
    Reader("rosbag2", (".db3", ".mcap", ""), lambda p, h: sniff_rosbag(p, h) == "ros2", iter_rosbag),
    Reader("hokuyo_dat", (".dat",), lambda p, h: sniff_hokuyo_dat(h), iter_hokuyo_dat),
    Reader("ydlidar_dat", (".dat", ".csv"), lambda p, h: sniff_ydlidar_dat(h), iter_ydlidar_dat),
)

#: Depth captures, recognised by content in this order; ``read`` returns the :class:`Capture` (frames lazy).
CAPTURE_READERS: dict[str, Reader[Capture]] = _table(
    Reader("stray", (), lambda p, h: is_stray(p), read_stray),
    Reader("arkit-raw", (), lambda p, h: is_arkit_raw(p), read_arkit_raw),
    Reader("3dscanner", (), lambda p, h: is_scanner3d(p), read_scanner3d),
    Reader("7scenes", (), lambda p, h: is_sevenscenes(p), read_sevenscenes),
    Reader("tum-rgbd", (), lambda p, h: is_tum_rgbd(p), read_tum_rgbd),
    Reader("rosbag", (), lambda p, h: is_depth_rosbag(p), read_depth_rosbag),
)


def suffix_of(path: Path) -> str:
    """The suffix the readers claim: the file's, lower case; "" for a folder."""
    if path.is_dir():
        return ""
    return path.suffix.lower()


def read_head(path: Path, size: int = 4096) -> bytes:
    """The first ``size`` bytes of the file, decompressed when it is gzip; empty for a directory."""
    if path.is_dir():
        return b""
    try:
        with path.open("rb") as raw:
            head = raw.read(size)
        if head.startswith(GZIP_MAGIC):
            with gzip.open(path, "rb") as gz:
                return gz.read(size)
    except (OSError, EOFError, zlib.error):
        return head if "head" in locals() else b""
    return head


def choose(readers: Mapping[str, Reader[T]], path: Path, head: bytes) -> tuple[str | None, list[str]]:
    """The name of the first reader that recognises the file (those claiming its suffix first, then the
    rest, each in table order) or None; and the names of those claiming the suffix (for the error message)."""
    suffix = suffix_of(path)
    by_suffix = [name for name, r in readers.items() if suffix in r.suffixes]
    for name in by_suffix + [name for name in readers if name not in by_suffix]:
        if readers[name].sniff(path, head):
            return name, by_suffix
    return None, by_suffix
