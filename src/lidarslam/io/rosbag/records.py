"""ROS1 bags (format 2.0, http://wiki.ros.org/Bags/Format/2.0) read record by record, ignoring the index.

rosbags' ROS1 reader trusts the bag's index; when the index is broken (``hokuyo-rosbag1/demo.bag``: the first
chunk's index-data record declares 5560 bytes for 278 entries of 12 bytes, 3336) or was never written (an
interrupted recording), it refuses the whole bag. :func:`scan_ros1_records` walks the file record by record
instead, decompresses each chunk (none / bz2 / lz4), collects the connection and message-data records and
leaves deserialisation to rosbags' typesys; :class:`RecordScanReader` serves those messages as the part of
rosbags' ``AnyReader`` the depth reader uses.
"""

from __future__ import annotations

import bisect
import bz2
import heapq
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lidarslam.errors import ReaderError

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


@dataclass(frozen=True)
class ScannedConnection:
    """A topic of a record-scanned bag, as rosbags' Connection names it (id, topic, message type)."""

    id: int
    topic: str
    msgtype: str


class RecordScanReader:
    """The part of rosbags' AnyReader the depth reader uses, over :func:`scan_ros1_records`: a ROS1 bag whose
    index rosbags refuses (broken, or never written by an interrupted recording), held in memory."""

    def __init__(self, path: Path) -> None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self._store = get_typestore(Stores.ROS1_NOETIC)
        self._by_conn: dict[int, list[tuple[int, bytes]]] = {}
        self.connections: list[ScannedConnection] = []
        ids: dict[tuple[str, str], int] = {}
        try:
            messages = scan_ros1_records(path)  # in time order
        except ReaderError:
            raise
        except Exception as err:  # a record header without its fields (KeyError), a short time field ...
            raise ReaderError(f"{path}: malformed record: {err!r}") from err
        for m in messages:
            key = (m.topic, m.msgtype)
            if key not in ids:
                ids[key] = len(self.connections)
                self.connections.append(ScannedConnection(ids[key], m.topic, m.msgtype))
                try:
                    self._store.register(get_types_from_msg(m.msgdef, m.msgtype) if m.msgdef else {})
                except Exception as err:  # rosbags' TypesysError on a corrupt definition
                    raise ReaderError(f"{path}: the message definition of {m.topic} cannot be parsed: {err}") from err
            self._by_conn.setdefault(ids[key], []).append((m.time_ns, m.data))
        self.readers = [self]

    def messages(self, connections: Iterable[ScannedConnection] = (), start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[ScannedConnection, int, bytes]]:
        chosen = list(connections) or self.connections
        streams = []
        for c in chosen:
            rows = self._by_conn.get(c.id, [])
            lo = 0 if start is None else bisect.bisect_left(rows, start, key=lambda r: r[0])
            hi = len(rows) if stop is None else bisect.bisect_left(rows, stop, key=lambda r: r[0])
            streams.append([(t, c.id, data) for t, data in rows[lo:hi]])
        for t, cid, data in heapq.merge(*streams, key=lambda r: r[0]):
            yield self.connections[cid], t, data

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self._store.deserialize_ros1(raw, msgtype)

    def close(self) -> None:
        """Nothing to close: the bag was read at once."""
