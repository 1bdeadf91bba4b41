"""``sensor_msgs/LaserScan`` from ROS1 bags (``.bag``) and ROS2 bags (folders, ``.db3``, ``.mcap``).

Reading goes through the ``rosbags`` library. Its ROS1 reader trusts the bag's index; when the index is
broken (``hokuyo-rosbag1/demo.bag``: the first chunk's index-data record declares 5560 bytes for 278
entries of 12 bytes, 3336) it refuses the whole bag, so :func:`scan_ros1_records` walks the file record by
record instead (ROS bag format 2.0: http://wiki.ros.org/Bags/Format/2.0), decompresses each chunk
(none / bz2 / lz4), collects the connection and message-data records and leaves deserialisation to
rosbags' typesys. Writers for both ROS versions exist for roundtrip tests and exports.
"""

from __future__ import annotations

import bz2
import math
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lidarslam.errors import ReaderError, ScanError, WriterError
from lidarslam.types import LaserScan

LASERSCAN = "sensor_msgs/msg/LaserScan"
ROS1_MAGIC = b"#ROSBAG V2.0\n"
_OP_MSG, _OP_HEADER, _OP_INDEX, _OP_CHUNK, _OP_CHUNK_INFO, _OP_CONN = 0x02, 0x03, 0x04, 0x05, 0x06, 0x07
_U32 = struct.Struct("<I")


@dataclass(frozen=True)
class RawMessage:
    """One serialised message of a bag: topic, ROS message type (``pkg/msg/Name``), its definition, time."""

    topic: str
    msgtype: str
    msgdef: str
    time_ns: int
    data: bytes


# --- ROS1 fallback: a record-by-record scan --------------------------------------------------------------


def _header_fields(buf: bytes, where: str) -> dict[str, bytes]:
    fields: dict[str, bytes] = {}
    i = 0
    while i < len(buf):
        if i + 4 > len(buf):
            raise ReaderError(f"{where}: record header truncated")
        (flen,) = _U32.unpack_from(buf, i)
        field = buf[i + 4 : i + 4 + flen]
        if len(field) != flen or b"=" not in field:
            raise ReaderError(f"{where}: malformed record header field")
        name, _, value = field.partition(b"=")
        fields[name.decode("latin-1")] = value
        i += 4 + flen
    return fields


def _records(buf: bytes | memoryview, base: int, path: Path) -> Iterator[tuple[int, dict[str, bytes], int, int]]:
    """``(offset, header, data_start, data_len)`` of the records in ``buf`` (offsets relative to ``base``)."""
    pos = 0
    n = len(buf)
    while pos < n:
        where = f"{path}: byte {base + pos}"
        if pos + 4 > n:
            raise ReaderError(f"{where}: record truncated (no header length)")
        (hlen,) = _U32.unpack_from(buf, pos)
        if pos + 8 + hlen > n:
            raise ReaderError(f"{where}: record truncated (header of {hlen} bytes runs past the end)")
        header = _header_fields(bytes(buf[pos + 4 : pos + 4 + hlen]), where)
        (dlen,) = _U32.unpack_from(buf, pos + 4 + hlen)
        start = pos + 8 + hlen
        if "op" not in header:
            raise ReaderError(f"{where}: record header has no op field (not a ROS bag 2.0 record)")
        yield pos, header, start, dlen
        pos = start + dlen


def _is_record_at(buf: bytes, pos: int) -> bool:
    if pos == len(buf):
        return True
    if pos + 8 > len(buf):
        return False
    (hlen,) = _U32.unpack_from(buf, pos)
    if pos + 8 + hlen > len(buf):
        return False
    try:
        return "op" in _header_fields(buf[pos + 4 : pos + 4 + hlen], "probe")
    except ReaderError:
        return False


def _decompress(kind: str, data: bytes, size: int, where: str) -> bytes:
    try:
        if kind == "none":
            out = data
        elif kind == "bz2":
            out = bz2.decompress(data)
        elif kind == "lz4":
            import lz4.frame

            out = lz4.frame.decompress(data)
        else:
            raise ReaderError(f"{where}: unknown chunk compression {kind!r}")
    except (OSError, ValueError, RuntimeError) as err:
        raise ReaderError(f"{where}: {kind} chunk does not decompress ({err})") from err
    if len(out) != size:
        raise ReaderError(f"{where}: chunk holds {len(out)} bytes, its header says {size}")
    return out


def _connection(header: dict[str, bytes], data: bytes, where: str) -> tuple[int, str, str, str]:
    fields = _header_fields(data, where)
    conn = _U32.unpack(header["conn"])[0]
    topic = header.get("topic", fields.get("topic", b"")).decode("utf-8", "replace")
    msgtype = fields.get("type", b"").decode("utf-8", "replace")
    if not msgtype:
        raise ReaderError(f"{where}: connection {conn} has no message type")
    return conn, topic, msgtype, fields.get("message_definition", b"").decode("utf-8", "replace")


def scan_ros1_records(path: str | Path) -> list[RawMessage]:
    """Every message of a ROS1 (v2.0) bag found by walking its records, ignoring the index; time order.

    Index-data records whose declared length disagrees with their entry count (12 bytes each) are
    skipped by the length that lands on the next record. Raises :class:`ReaderError` with the byte offset
    on anything malformed or truncated.
    """
    from rosbags.typesys.msg import normalize_msgtype

    p = Path(path)
    try:
        buf = p.read_bytes()
    except OSError as err:
        raise ReaderError(f"{p}: cannot read: {err}") from err
    if not buf.startswith(ROS1_MAGIC):
        raise ReaderError(f"{p}: not a ROS1 bag v2.0 (magic {buf[:13]!r})")
    found = _FoundRecords(normalize_msgtype)
    pos = len(ROS1_MAGIC)
    while pos < len(buf):
        pos = _walk_record(buf, pos, p, found)
    out = []
    for conn, t, data in found.pending:
        if conn not in found.conns:
            raise ReaderError(f"{p}: a message refers to connection {conn}, which the bag never defines")
        topic, msgtype, msgdef = found.conns[conn]
        out.append(RawMessage(topic, msgtype, msgdef, t, data))
    out.sort(key=lambda m: m.time_ns)
    return out


class _FoundRecords:
    """What the record walk collects: connections (id -> topic, type, definition), messages (conn, time, data)."""

    def __init__(self, normalize_msgtype: Any) -> None:
        self.normalize_msgtype = normalize_msgtype
        self.conns: dict[int, tuple[str, str, str]] = {}
        self.pending: list[tuple[int, int, bytes]] = []

    def take(self, header: dict[str, bytes], data: bytes, where: str) -> bool:
        """Keep a connection or message-data record; False for a record of another op."""
        op = header["op"][0]
        if op == _OP_CONN:
            c, topic, msgtype, msgdef = _connection(header, data, where)
            self.conns[c] = (topic, self.normalize_msgtype(msgtype), msgdef)
        elif op == _OP_MSG:
            sec, nsec = struct.unpack("<II", header["time"])
            self.pending.append((_U32.unpack(header["conn"])[0], sec * 1_000_000_000 + nsec, data))
        else:
            return False
        return True


def _walk_record(buf: bytes, pos: int, p: Path, found: _FoundRecords) -> int:
    """Take the record at ``pos`` (a chunk: the records inside it); the position of the next record."""
    off, header, start, dlen = next(_records(memoryview(buf)[pos:], pos, p))
    where = f"{p}: byte {pos + off}"
    op = header["op"][0]
    end = pos + start + dlen
    if op == _OP_INDEX and "count" in header and _U32.unpack(header.get("ver", b"\x01\0\0\0"))[0] == 1:
        spec_end = pos + start + 12 * _U32.unpack(header["count"])[0]
        if end != spec_end and not _is_record_at(buf, end) and _is_record_at(buf, spec_end):
            end = spec_end  # the declared data length is wrong; the entry count is right
    if end > len(buf):
        raise ReaderError(f"{where}: record data of {dlen} bytes runs past the end of the file (truncated?)")
    data = buf[pos + start : end]
    if op == _OP_CHUNK:
        kind = header.get("compression", b"none").decode("latin-1")
        chunk = _decompress(kind, data, _U32.unpack(header["size"])[0], where)
        for _, h, s, n in _records(chunk, pos + start, p):
            inner = chunk[s : s + n]
            if len(inner) != n:
                raise ReaderError(f"{where}: a record inside the chunk is truncated")
            found.take(h, inner, where)
    elif not found.take(header, data, where) and op not in (_OP_HEADER, _OP_INDEX, _OP_CHUNK_INFO):
        # unchunked connection and message records are not written by rosbag, but are valid
        raise ReaderError(f"{where}: unknown record op {op:#04x}")
    return end


# --- conversion ----------------------------------------------------------------------------------------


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
    try:
        return LaserScan(ranges=ranges, angles=angles, stamp=stamp, range_min=rmin, range_max=rmax)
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


def _guarded(messages: Iterator[Any], p: Path) -> Iterator[Any]:
    """rosbags' message iterator, its assorted errors on corrupt chunks turned into :class:`ReaderError`."""
    while True:
        try:
            item = next(messages)
        except StopIteration:
            return
        except Exception as err:  # rosbags' ReaderError, OSError (bz2), struct.error, lz4 and sqlite errors
            raise ReaderError(f"{p}: messages cannot be read (corrupt chunk or database?): {err!r}") from err
        yield item


def _bag_paths(p: Path) -> Path:
    if p.is_dir():
        if not (p / "metadata.yaml").exists():
            raise ReaderError(f"{p}: a ROS2 bag folder needs metadata.yaml")
        return p
    if p.suffix in (".db3", ".mcap"):
        if not (p.parent / "metadata.yaml").exists():
            raise ReaderError(f"{p}: a ROS2 storage file needs the bag folder's metadata.yaml beside it")
        return p.parent
    return p


def iter_rosbag(path: str | Path, *, topic: str | None = None) -> Iterator[LaserScan]:
    """The LaserScans of one topic (the only LaserScan topic when None) of a ROS1 or ROS2 bag, in time order."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise ReaderError(f"{p}: no such bag")
    bag = _bag_paths(p)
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
        for i, (conn, t, raw) in enumerate(_guarded(reader.messages(connections=conns), p)):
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


# --- writers -------------------------------------------------------------------------------------------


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
        time_increment=0.0,
        scan_time=0.0,
        range_min=float(scan.range_min),
        range_max=float(scan.range_max),
        ranges=scan.ranges.astype(np.float32),
        intensities=np.zeros(0, dtype=np.float32),
    )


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


def sniff_rosbag(path: Path, head: bytes) -> str | None:
    """``"ros1"``, ``"ros2"`` or None from the path and its first bytes."""
    if head.startswith(ROS1_MAGIC):
        return "ros1"
    if path.is_dir() and (path / "metadata.yaml").exists():
        return "ros2"
    if head.startswith(b"SQLite format 3\x00") or head.startswith(b"\x89MCAP"):
        return "ros2"
    return None
