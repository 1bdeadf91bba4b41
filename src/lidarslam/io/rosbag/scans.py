"""``sensor_msgs/LaserScan`` from ROS1 bags (``.bag``) and ROS2 bags (folders, ``.db3``, ``.mcap``), and written.

Reading goes through the ``rosbags`` library; a ROS1 bag whose index it refuses is read by the record walk of
:mod:`lidarslam.io.rosbag.records`. Writers for both ROS versions exist for roundtrip tests and exports.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from lidarslam.errors import ReaderError, ScanError, WriterError
from lidarslam.io.rosbag.bags import bag_path, bag_writer, guarded_messages
from lidarslam.io.rosbag.records import scan_ros1_records
from lidarslam.types import LaserScan

LASERSCAN = "sensor_msgs/msg/LaserScan"


# --- reading -------------------------------------------------------------------------------------------


def scan_from_message(msg: Any, time_ns: int, where: str) -> LaserScan:
    """A :class:`LaserScan` from a deserialised ``sensor_msgs/LaserScan`` (header stamp, else bag time)."""
    ranges = np.asarray(msg.ranges, dtype=np.float64)
    angles = float(msg.angle_min) + float(msg.angle_increment) * np.arange(ranges.size, dtype=np.float64)
    stamp_obj = msg.header.stamp
    stamp = float(stamp_obj.sec) + 1e-9 * float(stamp_obj.nanosec)
    if stamp == 0.0:
        stamp = time_ns * 1e-9
    rmin = float(msg.range_min) if math.isfinite(msg.range_min) and msg.range_min > 0 else 0.0
    rmax = float(msg.range_max) if msg.range_max > rmin else math.inf
    # The beams' timing when the driver fills it in (a sweep longer than a second is not a scanner's).
    dt = float(msg.time_increment)
    dt = dt if math.isfinite(dt) and abs(dt) * ranges.size <= 1.0 else 0.0
    try:
        return LaserScan(ranges=ranges, angles=angles, stamp=stamp, range_min=rmin, range_max=rmax, time_increment=dt)
    except ScanError as err:
        raise ReaderError(f"{where}: {err}") from err


def _select_topic(topics: dict[str, str], topic: str | None, path: Path) -> str:
    scans = sorted(t for t, typ in topics.items() if typ == LASERSCAN)
    if topic is not None:
        if topic not in topics:
            raise ReaderError(f"{path}: no topic {topic!r}; topics: {', '.join(sorted(topics)) or 'none'}")
        if topics[topic] != LASERSCAN:
            raise ReaderError(f"{path}: topic {topic!r} is {topics[topic]}, not {LASERSCAN}")
        return topic
    if not scans:
        raise ReaderError(f"{path}: no {LASERSCAN} topic; topics: {', '.join(sorted(topics)) or 'none'}")
    if len(scans) > 1:
        raise ReaderError(f"{path}: several LaserScan topics ({', '.join(scans)}); choose one with topic=")
    return scans[0]


def _iter_ros1_fallback(p: Path, topic: str | None) -> Iterator[LaserScan]:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    messages = scan_ros1_records(p)
    chosen = _select_topic({m.topic: m.msgtype for m in messages}, topic, p)
    store = get_typestore(Stores.ROS1_NOETIC)
    first = next(m for m in messages if m.topic == chosen)
    if first.msgdef:
        try:
            store.register(get_types_from_msg(first.msgdef, first.msgtype))
        except Exception as err:  # rosbags' TypesysError and friends on a corrupt definition
            raise ReaderError(f"{p}: the message definition of {chosen} cannot be parsed: {err}") from err
    for i, m in enumerate(mm for mm in messages if mm.topic == chosen):
        try:
            msg = store.deserialize_ros1(m.data, m.msgtype)
        except Exception as err:  # rosbags raises assorted errors on bad payloads
            raise ReaderError(f"{p}: message {i} on {chosen} does not deserialise: {err}") from err
        yield scan_from_message(msg, m.time_ns, f"{p}: message {i} on {chosen}")


def iter_rosbag(path: str | Path, *, topic: str | None = None) -> Iterator[LaserScan]:
    """The LaserScans of one topic (the only LaserScan topic when None) of a ROS1 or ROS2 bag, in time order."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise ReaderError(f"{p}: no such bag")
    bag = bag_path(p)
    is_ros1 = bag.is_file()
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as err:  # rosbags' reader fails with ReaderError, AssertionError, struct.error ...
        if not is_ros1:
            raise ReaderError(f"{p}: rosbags cannot open this ROS2 bag: {err!r}") from err
        # the index is unusable: read the records themselves
        yield from _iter_ros1_fallback(p, topic)
        return
    try:
        chosen = _select_topic({c.topic: c.msgtype for c in reader.connections}, topic, p)
        conns = [c for c in reader.connections if c.topic == chosen]
        for i, (conn, t, raw) in enumerate(guarded_messages(reader.messages(connections=conns), p)):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as err:
                raise ReaderError(f"{p}: message {i} on {chosen} does not deserialise: {err}") from err
            yield scan_from_message(msg, t, f"{p}: message {i} on {chosen}")
    finally:
        reader.close()


def read_rosbag(path: str | Path, *, topic: str | None = None) -> list[LaserScan]:
    """:func:`iter_rosbag` as a list."""
    return list(iter_rosbag(path, topic=topic))


# --- writing -------------------------------------------------------------------------------------------


def _message(store: Any, scan: LaserScan, seq: int, frame_id: str, ros1: bool) -> Any:
    t = store.types
    n = scan.beam_count
    inc = float(scan.angles[1] - scan.angles[0]) if n > 1 else 0.0
    if n > 1 and not np.allclose(np.diff(scan.angles), inc, atol=1e-7):
        raise WriterError(f"scan {seq}: sensor_msgs/LaserScan needs evenly spaced beams")
    sec = math.floor(scan.stamp)
    stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((scan.stamp - sec) * 1e9) % 1_000_000_000)
    header_cls = t["std_msgs/msg/Header"]
    header = header_cls(seq=seq, stamp=stamp, frame_id=frame_id) if ros1 else header_cls(stamp=stamp, frame_id=frame_id)
    return t[LASERSCAN](
        header=header,
        angle_min=float(scan.angles[0]),
        angle_max=float(scan.angles[-1]),
        angle_increment=inc,
        time_increment=float(scan.time_increment),
        scan_time=0.0,
        range_min=float(scan.range_min),
        range_max=float(scan.range_max),
        ranges=scan.ranges.astype(np.float32),
        intensities=np.zeros(0, dtype=np.float32),
    )


def write_rosbag(
    path: str | Path,
    scans: Iterable[LaserScan],
    *,
    topic: str = "/scan",
    frame_id: str = "laser",
    ros2: bool | None = None,
    compression: str | None = None,
    storage: str = "sqlite3",
) -> int:
    """Write scans as ``sensor_msgs/LaserScan``; returns the count.

    ros2: None decides by the name (``.bag`` is ROS1, anything else a ROS2 bag folder). compression: ROS1
    chunk compression ``"bz2"`` or ``"lz4"``. storage: ROS2 ``"sqlite3"`` or ``"mcap"``.
    """
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    as_ros2 = p.suffix != ".bag" if ros2 is None else ros2
    store = get_typestore(Stores.ROS2_HUMBLE if as_ros2 else Stores.ROS1_NOETIC)
    count = 0
    try:
        with bag_writer(p, ros2=as_ros2, storage=storage, compression=compression) as writer:
            conn = writer.add_connection(topic, LASERSCAN, typestore=store)
            for scan in scans:
                msg = _message(store, scan, count, frame_id, ros1=not as_ros2)
                data = store.serialize_cdr(msg, LASERSCAN) if as_ros2 else store.serialize_ros1(msg, LASERSCAN)
                writer.write(conn, round(scan.stamp * 1e9), data)
                count += 1
    except WriterError:
        raise
    except Exception as err:  # rosbags' WriterError, OSError
        raise WriterError(f"{p}: cannot write bag: {err}") from err
    return count
