"""One entry point for 2D scan files: pick the reader by suffix and by the file's content.

``read_scans(path)`` works for CARMEN logs (``.clf``, ``.log``, ``.gz``), ROS1 bags (``.bag``), ROS2 bags
(a folder with ``metadata.yaml``, ``.db3``, ``.mcap``), Hokuyo ``.dat`` and YDLIDAR ``.dat`` logs. The two
``.dat`` formats share a suffix, so the content decides (space-separated integers vs comma-separated
decimals). A file whose suffix no reader claims is sniffed by every reader.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from lidarslam.errors import ReaderError
from lidarslam.io import carmen, hokuyo_dat, rosbag, ydlidar_dat
from lidarslam.io._scan_common import read_head
from lidarslam.types import LaserScan


class ScanReader(Protocol):
    """A reader of one 2D scan format."""

    @property
    def name(self) -> str:
        """The key of the reader in :data:`READERS`."""
        ...

    @property
    def suffixes(self) -> tuple[str, ...]:
        """File name suffixes the format uses (lower case, with the dot; "" for folders)."""
        ...

    def sniff(self, path: Path, head: bytes) -> bool:
        """True when ``head`` (the first bytes, gunzipped) looks like this format."""
        ...

    def iter_scans(self, path: Path, **options: Any) -> Iterator[LaserScan]:
        """The file's scans in order; raises :class:`ReaderError` naming file and line on bad input."""
        ...


@dataclass(frozen=True)
class _FunctionReader:
    name: str
    suffixes: tuple[str, ...]
    sniffer: Callable[[Path, bytes], bool]
    reader: Callable[..., Iterator[LaserScan]]

    def sniff(self, path: Path, head: bytes) -> bool:
        return self.sniffer(path, head)

    def iter_scans(self, path: Path, **options: Any) -> Iterator[LaserScan]:
        return self.reader(path, **options)


def _sniff_carmen(path: Path, head: bytes) -> bool:
    for raw in head.splitlines()[:50]:
        tokens = raw.split()
        if not tokens or tokens[0].startswith(b"#"):
            continue
        return tokens[0].decode("latin-1") in carmen.KNOWN_MESSAGES
    return False


READERS: dict[str, ScanReader] = {
    "carmen": _FunctionReader("carmen", (".clf", ".log", ".gz", ".txt"), _sniff_carmen, carmen.iter_carmen),
    "rosbag1": _FunctionReader(
        "rosbag1", (".bag",), lambda p, h: rosbag.sniff_rosbag(p, h) == "ros1", rosbag.iter_rosbag
    ),
    "rosbag2": _FunctionReader(
        "rosbag2", (".db3", ".mcap", ""), lambda p, h: rosbag.sniff_rosbag(p, h) == "ros2", rosbag.iter_rosbag
    ),
    "hokuyo_dat": _FunctionReader(
        "hokuyo_dat", (".dat",), lambda p, h: hokuyo_dat.sniff_hokuyo_dat(h), hokuyo_dat.iter_hokuyo_dat
    ),
    "ydlidar_dat": _FunctionReader(
        "ydlidar_dat", (".dat", ".csv"), lambda p, h: ydlidar_dat.sniff_ydlidar_dat(h), ydlidar_dat.iter_ydlidar_dat
    ),
}


def _suffix(path: Path) -> str:
    if path.is_dir():
        return ""
    return path.suffix.lower()


def detect_format(path: str | Path) -> str:
    """The name of the reader in :data:`READERS` for this file: by suffix first, confirmed by content."""
    p = Path(path)
    if not p.exists():
        raise ReaderError(f"{p}: no such file or folder")
    head = read_head(p)
    if not p.is_dir() and not head:
        raise ReaderError(f"{p}: the file is empty")
    by_suffix = [name for name, r in READERS.items() if _suffix(p) in r.suffixes]
    for name in by_suffix:
        if READERS[name].sniff(p, head):
            return name
    for name, r in READERS.items():
        if name not in by_suffix and r.sniff(p, head):
            return name
    claimed = f"(suffix {_suffix(p)!r} suggests {', '.join(by_suffix)}, but the content does not match)"
    raise ReaderError(f"{p}: unknown 2D scan format {claimed if by_suffix else ''}".rstrip())


def iter_scans(path: str | Path, *, format: str | None = None, **options: Any) -> Iterator[LaserScan]:
    """The scans of a 2D scan file, in order; ``format`` (a key of :data:`READERS`) skips detection.

    options go to the reader (e.g. ``topic=`` for bags, ``range_max=`` for CARMEN logs).
    """
    p = Path(path)
    name = format or detect_format(p)
    if name not in READERS:
        raise ReaderError(f"{p}: unknown reader {name!r}; known: {', '.join(READERS)}")
    return READERS[name].iter_scans(p, **options)


def read_scans(path: str | Path, *, format: str | None = None, **options: Any) -> list[LaserScan]:
    """:func:`iter_scans` as a list; raises :class:`ReaderError` when the file holds no scan."""
    scans = list(iter_scans(path, format=format, **options))
    if not scans:
        raise ReaderError(f"{path}: no scans")
    return scans
