"""What the ROS bag readers and writers share: telling ROS1 from ROS2, the path rosbags opens, its message
iterator with its errors named, and rosbags' writers."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from lidarslam.errors import ReaderError
from lidarslam.io.rosbag.records import ROS1_MAGIC


def sniff_rosbag(path: Path, head: bytes) -> str | None:
    """``"ros1"``, ``"ros2"`` or None from the path and its first bytes."""
    if head.startswith(ROS1_MAGIC):
        return "ros1"
    if path.is_dir() and (path / "metadata.yaml").exists():
        return "ros2"
    if head.startswith(b"SQLite format 3\x00") or head.startswith(b"\x89MCAP"):
        return "ros2"
    return None


def bag_path(p: Path) -> Path:
    """The path rosbags opens: a ROS2 bag's folder (for a storage file too, beside its metadata.yaml), a ROS1 file."""
    if p.is_dir():
        if not (p / "metadata.yaml").exists():
            raise ReaderError(f"{p}: a ROS2 bag folder needs metadata.yaml")
        return p
    if p.suffix in (".db3", ".mcap"):
        if not (p.parent / "metadata.yaml").exists():
            raise ReaderError(f"{p}: a ROS2 storage file needs the bag folder's metadata.yaml beside it")
        return p.parent
    return p


def guarded_messages(messages: Iterator[Any], p: Path) -> Iterator[Any]:
    """rosbags' message iterator, its assorted errors on corrupt chunks turned into :class:`ReaderError`."""
    while True:
        try:
            item = next(messages)
        except StopIteration:
            return
        except Exception as err:  # rosbags' ReaderError, OSError (bz2), struct.error, lz4 and sqlite errors
            raise ReaderError(f"{p}: messages cannot be read (corrupt chunk or database?): {err!r}") from err
        yield item


def bag_writer(path: Path, *, ros2: bool, storage: str = "sqlite3", compression: str | None = None) -> Any:
    """An unopened rosbags writer (use it as a context manager): a ROS2 bag folder (storage ``"sqlite3"`` or
    ``"mcap"``) or a ROS1 ``.bag`` (chunk compression ``"bz2"`` / ``"lz4"`` or None)."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    if ros2:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        return Writer2(path, version=9, storage_plugin=plugin)
    writer = Writer1(path)
    if compression:
        writer.set_compression(Writer1.CompressionFormat[compression.upper()])
    return writer
