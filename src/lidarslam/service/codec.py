"""Frame upload formats: parse and validate what clients send, and the compact binary layouts stored in the database.

2D scan, binary (``application/octet-stream``, also the stored form, encoding ``ls2d-v1``), little-endian::

    offset size  field
    0      4     magic b"LS2D"
    4      2     version u16 = 1
    6      2     flags u16: bit0 odometry present, bit1 angles present
    8      4     seq u32 (0 .. 2**31-1)
    12     4     n u32, number of beams
    16     8     stamp f64, seconds
    24     24    odometry x, y, theta f64 (metres, radians; zeros when bit0 is clear)
    48     4n    ranges f32, metres (NaN, +inf or 0 = no return)
    48+4n  4n    angles f32, radians (only when bit1 is set; else the session's beam angles)

Depth frame, binary (``application/x-lidarslam-depth``, also the stored form, encoding ``lsdp-v1``)::

    0      4     magic b"LSDP"
    4      2     version u16 = 1
    6      2     flags u16: bit0 pose, bit1 confidence, bit2 intrinsics, bit3 depth is uint16 (else float32)
    8      4     seq u32
    12     4     width u32
    16     4     height u32
    20     8     stamp f64, seconds
    28     8     depth_scale f64, metres per unit of uint16 depth (e.g. 0.001 for millimetres)
    36     32    fx, fy, cx, cy f64, pixels (used when bit2 is set; else the session's intrinsics)
    68     128   T_world_camera 4x4 f64 row-major (device pose; used when bit0 is set)
    196    ...   depth, width*height f32 metres or u16 units, row-major
    ...    ...   confidence, width*height u8 (0 low, 1 medium, 2 high) when bit1 is set
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ServiceError

SCAN_MAGIC = b"LS2D"
DEPTH_MAGIC = b"LSDP"
SCAN_HEADER = struct.Struct("<4sHHIId3d")
DEPTH_HEADER = struct.Struct("<4sHHIIIdd4d16d")
SCAN_ENCODING = "ls2d-v1"
DEPTH_ENCODING = "lsdp-v1"
MAX_ABS_RANGE_M = 1000.0

F_ODOM, F_ANGLES = 1, 2
F_POSE, F_CONF, F_INTR, F_U16 = 1, 2, 4, 8


class UploadError(ServiceError):
    """An upload that cannot be accepted; ``status`` is the HTTP status to answer with (4xx)."""

    def __init__(self, message: str, status: int = 400, field: str | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.field = field


@dataclass(frozen=True, eq=False)
class ScanUpload:
    """A validated 2D scan: ranges (N,) float32 metres, angles (N,) float32 radians or None, odom (x, y, theta)."""

    seq: int
    stamp: float
    ranges: NDArray[np.float32]
    angles: NDArray[np.float32] | None
    odom: tuple[float, float, float] | None

    def encode(self) -> bytes:
        flags = (F_ODOM if self.odom is not None else 0) | (F_ANGLES if self.angles is not None else 0)
        odom = self.odom or (0.0, 0.0, 0.0)
        head = SCAN_HEADER.pack(SCAN_MAGIC, 1, flags, self.seq, self.ranges.size, self.stamp, *odom)
        parts = [head, self.ranges.astype("<f4").tobytes()]
        if self.angles is not None:
            parts.append(self.angles.astype("<f4").tobytes())
        return b"".join(parts)


@dataclass(frozen=True, eq=False)
class DepthUpload:
    """A validated depth frame: depth (H, W) float32 metres or uint16 units times ``depth_scale``."""

    seq: int
    stamp: float
    depth: NDArray[Any]
    depth_scale: float
    confidence: NDArray[np.uint8] | None
    intrinsics: tuple[float, float, float, float] | None
    pose: NDArray[np.float64] | None

    def depth_m(self) -> NDArray[np.float32]:
        if self.depth.dtype == np.uint16:
            return (self.depth.astype(np.float32) * np.float32(self.depth_scale)).astype(np.float32)
        return self.depth.astype(np.float32)

    def encode(self) -> bytes:
        u16 = self.depth.dtype == np.uint16
        flags = (
            (F_POSE if self.pose is not None else 0)
            | (F_CONF if self.confidence is not None else 0)
            | (F_INTR if self.intrinsics is not None else 0)
            | (F_U16 if u16 else 0)
        )
        h, w = self.depth.shape
        intr = self.intrinsics or (0.0, 0.0, 0.0, 0.0)
        pose = self.pose.reshape(-1) if self.pose is not None else np.zeros(16)
        head = DEPTH_HEADER.pack(
            DEPTH_MAGIC, 1, flags, self.seq, w, h, self.stamp, self.depth_scale, *intr, *pose.tolist()
        )
        parts = [head, self.depth.astype("<u2" if u16 else "<f4").tobytes()]
        if self.confidence is not None:
            parts.append(self.confidence.astype(np.uint8).tobytes())
        return b"".join(parts)


# ---------------------------------------------------------------- shared checks


def check_seq(value: Any, max_seq: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise UploadError(f"seq must be an integer, got {type(value).__name__}", 422, "seq")
    if not 0 <= value <= max_seq:
        raise UploadError(f"seq {value} is out of range [0, {max_seq}]", 422, "seq")
    return value


def check_finite(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UploadError(f"{name} must be a number, got {type(value).__name__}", 422, name)
    out = float(value)
    if not np.isfinite(out):
        raise UploadError(f"{name} must be finite, got {out}", 422, name)
    return out


def check_ranges(ranges: NDArray[np.float32], max_beams: int) -> NDArray[np.float32]:
    if ranges.ndim != 1 or ranges.size == 0:
        raise UploadError("ranges must be a non-empty list of numbers", 422, "ranges")
    if ranges.size > max_beams:
        raise UploadError(f"scan has {ranges.size} beams, the limit is {max_beams}", 413, "ranges")
    with np.errstate(invalid="ignore"):
        bad = np.isfinite(ranges) & ((ranges < 0.0) | (ranges > MAX_ABS_RANGE_M))
        bad |= np.isneginf(ranges)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise UploadError(
            f"ranges[{i}] = {float(ranges[i])} is negative or beyond {MAX_ABS_RANGE_M} m"
            " (use NaN, +inf or 0 for no return)",
            422,
            "ranges",
        )
    return ranges


def check_angles(angles: NDArray[np.float32], n: int) -> NDArray[np.float32]:
    if angles.ndim != 1 or angles.size != n:
        raise UploadError(f"angles has {angles.size} values but ranges has {n}", 422, "angles")
    if not np.all(np.isfinite(angles)):
        raise UploadError("angles contain NaN or inf", 422, "angles")
    if np.any(np.abs(angles) > 4 * np.pi):
        raise UploadError("angles must be radians within [-4π, 4π]", 422, "angles")
    return angles


def _float_list(value: Any, name: str, max_len: int) -> NDArray[np.float32]:
    if not isinstance(value, list):
        raise UploadError(f"{name} must be a list of numbers", 422, name)
    if len(value) > max_len:
        raise UploadError(f"{name} has {len(value)} values, the limit is {max_len}", 413, name)
    out = np.empty(len(value), dtype=np.float32)
    for i, v in enumerate(value):
        if v is None:  # JSON has no NaN: null means no return
            out[i] = np.nan
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise UploadError(f"{name}[{i}] must be a number or null, got {type(v).__name__}", 422, name)
        else:
            out[i] = np.float32(v) if abs(v) < 3e38 else np.float32(np.inf if v > 0 else -np.inf)  # no float(10**400)
    return out


def check_pose_matrix(value: Any, name: str = "pose") -> NDArray[np.float64]:
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise UploadError(f"{name} must be 16 numbers (a row-major 4x4 matrix)", 422, name) from err
    if T.size != 16:
        raise UploadError(f"{name} must have 16 numbers (row-major 4x4), got {T.size}", 422, name)
    T = T.reshape(4, 4)
    if not np.all(np.isfinite(T)):
        raise UploadError(f"{name} contains NaN or inf", 422, name)
    return T


def check_intrinsics(value: Any, width: int, height: int, name: str = "intrinsics") -> tuple[float, ...]:
    if isinstance(value, dict):
        try:
            vals = [value[k] for k in ("fx", "fy", "cx", "cy")]
        except KeyError as err:
            raise UploadError(f"{name} needs fx, fy, cx, cy (missing {err.args[0]})", 422, name) from err
    elif isinstance(value, (list, tuple)) and len(value) == 4:
        vals = list(value)
    else:
        raise UploadError(f"{name} must be an object with fx, fy, cx, cy", 422, name)
    fx, fy, cx, cy = (check_finite(v, f"{name}.{k}") for v, k in zip(vals, ("fx", "fy", "cx", "cy"), strict=True))
    if fx <= 0 or fy <= 0:
        raise UploadError(f"{name}: fx and fy must be positive, got {fx}, {fy}", 422, name)
    if width > 0 and not (0 <= cx <= width and 0 <= cy <= height):
        raise UploadError(f"{name}: principal point ({cx}, {cy}) lies outside the {width}x{height} image", 422, name)
    return (fx, fy, cx, cy)


# ---------------------------------------------------------------- 2D scans


def parse_scan_json(obj: Any, *, max_seq: int, max_beams: int) -> ScanUpload:
    """A 2D scan from JSON: ``{"seq", "stamp", "ranges": [...], "angles"?: [...], "odom"?: [x, y, theta]}``."""
    if not isinstance(obj, dict):
        raise UploadError("the JSON body must be an object", 422)
    unknown = set(obj) - {"seq", "stamp", "ranges", "angles", "odom"}
    if unknown:
        raise UploadError(f"unknown fields: {sorted(unknown)}", 422)
    for key in ("seq", "stamp", "ranges"):
        if key not in obj:
            raise UploadError(f"missing field {key!r}", 422, key)
    seq = check_seq(obj["seq"], max_seq)
    stamp = check_finite(obj["stamp"], "stamp")
    ranges = check_ranges(_float_list(obj["ranges"], "ranges", max_beams), max_beams)
    angles = None
    if obj.get("angles") is not None:
        angles = check_angles(_float_list(obj["angles"], "angles", max_beams), ranges.size)
    odom = None
    if obj.get("odom") is not None:
        od = obj["odom"]
        if not isinstance(od, list) or len(od) != 3:
            raise UploadError("odom must be [x, y, theta]", 422, "odom")
        odom = (check_finite(od[0], "odom.x"), check_finite(od[1], "odom.y"), check_finite(od[2], "odom.theta"))
    return ScanUpload(seq, stamp, ranges, angles, odom)


def parse_scan_binary(body: bytes, *, max_seq: int, max_beams: int) -> ScanUpload:
    """A 2D scan from the LS2D binary layout (see the module docstring)."""
    if len(body) < SCAN_HEADER.size:
        raise UploadError(f"binary scan is {len(body)} bytes, shorter than its {SCAN_HEADER.size}-byte header")
    magic, version, flags, seq, n, stamp, ox, oy, oth = SCAN_HEADER.unpack_from(body)
    if magic != SCAN_MAGIC:
        raise UploadError(f"binary scan must start with {SCAN_MAGIC!r}, got {magic!r}")
    if version != 1:
        raise UploadError(f"binary scan version {version} is not supported (only 1)")
    if flags & ~(F_ODOM | F_ANGLES):
        raise UploadError(f"binary scan flags {flags:#x} has unknown bits")
    check_seq(seq, max_seq)
    if n == 0 or n > max_beams:
        raise UploadError(f"binary scan has {n} beams; allowed 1..{max_beams}", 422, "n")
    expected = SCAN_HEADER.size + 4 * n * (2 if flags & F_ANGLES else 1)
    if len(body) != expected:
        raise UploadError(f"binary scan with {n} beams must be {expected} bytes, got {len(body)}")
    stamp = check_finite(stamp, "stamp")
    ranges = check_ranges(np.frombuffer(body, "<f4", n, SCAN_HEADER.size).astype(np.float32), max_beams)
    angles = None
    if flags & F_ANGLES:
        angles = check_angles(np.frombuffer(body, "<f4", n, SCAN_HEADER.size + 4 * n).astype(np.float32), n)
    odom = None
    if flags & F_ODOM:
        odom = (check_finite(ox, "odom.x"), check_finite(oy, "odom.y"), check_finite(oth, "odom.theta"))
    return ScanUpload(seq, stamp, ranges, angles, odom)


def decode_scan(payload: bytes) -> ScanUpload:
    """The stored form back (trusted: it was validated on upload)."""
    return parse_scan_binary(payload, max_seq=2**32, max_beams=2**31)


# ---------------------------------------------------------------- depth frames


def png_header(data: bytes, name: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR, read before decoding anything."""
    if len(data) < 33 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        raise UploadError(f"{name} is not a PNG image", 415, name)
    width, height, bit_depth, colour = struct.unpack(">IIBB", data[16:26])
    if zlib.crc32(data[12:29]) & 0xFFFFFFFF != struct.unpack(">I", data[29:33])[0]:
        raise UploadError(f"{name}: PNG header checksum is wrong (corrupted upload?)", 400, name)
    return width, height, bit_depth, colour


def check_image_size(width: int, height: int, max_pixels: int, name: str) -> None:
    if width < 2 or height < 2:
        raise UploadError(f"{name} is {width}x{height}; at least 2x2 pixels are needed", 422, name)
    if width * height > max_pixels:
        raise UploadError(f"{name} is {width}x{height} = {width * height} pixels; the limit is {max_pixels}", 413, name)


def decode_png(data: bytes, name: str, *, bit_depth: int, max_pixels: int) -> NDArray[Any]:
    """A single-channel PNG of the given bit depth as (H, W) uint16/uint8; the size is checked before decoding."""
    from PIL import Image

    width, height, depth, colour = png_header(data, name)
    check_image_size(width, height, max_pixels, name)
    if colour != 0 or depth != bit_depth:
        raise UploadError(
            f"{name} must be a {bit_depth}-bit greyscale PNG, got bit depth {depth} colour type {colour}", 415, name
        )
    try:
        with Image.open(io.BytesIO(data)) as img:
            img.load()
            arr = np.asarray(img)
    except Exception as err:  # PIL raises many types for corrupt streams
        raise UploadError(f"{name}: PNG cannot be decoded ({err})", 400, name) from err
    if arr.shape != (height, width):
        raise UploadError(f"{name}: decoded to shape {arr.shape}, header said {height}x{width}", 400, name)
    return arr.astype(np.uint16 if bit_depth == 16 else np.uint8)


def check_depth_values(depth: NDArray[Any]) -> None:
    if depth.dtype == np.uint16:
        return
    with np.errstate(invalid="ignore"):
        bad = np.isfinite(depth) & ((depth < 0.0) | (depth > MAX_ABS_RANGE_M))
        bad |= np.isneginf(depth)
    if bad.any():
        r, c = (int(v[0]) for v in np.nonzero(bad))
        raise UploadError(
            f"depth[{r}, {c}] = {float(depth[r, c])} is negative or beyond {MAX_ABS_RANGE_M} m (use 0 or NaN)",
            422,
            "depth",
        )


def parse_depth_binary(body: bytes, *, max_seq: int, max_pixels: int) -> DepthUpload:
    """A depth frame from the LSDP binary layout (see the module docstring)."""
    if len(body) < DEPTH_HEADER.size:
        raise UploadError(f"binary depth frame is {len(body)} bytes, shorter than its {DEPTH_HEADER.size}-byte header")
    vals = DEPTH_HEADER.unpack_from(body)
    magic, version, flags, seq, width, height, stamp, scale = vals[:8]
    intr, pose = vals[8:12], vals[12:28]
    if magic != DEPTH_MAGIC:
        raise UploadError(f"binary depth frame must start with {DEPTH_MAGIC!r}, got {magic!r}")
    if version != 1:
        raise UploadError(f"binary depth frame version {version} is not supported (only 1)")
    if flags & ~(F_POSE | F_CONF | F_INTR | F_U16):
        raise UploadError(f"binary depth flags {flags:#x} has unknown bits")
    check_seq(seq, max_seq)
    check_image_size(width, height, max_pixels, "depth")
    bpp = 2 if flags & F_U16 else 4
    n = width * height
    expected = DEPTH_HEADER.size + n * bpp + (n if flags & F_CONF else 0)
    if len(body) != expected:
        raise UploadError(f"binary {width}x{height} depth frame must be {expected} bytes, got {len(body)}")
    stamp = check_finite(stamp, "stamp")
    off = DEPTH_HEADER.size
    depth = np.frombuffer(body, "<u2" if bpp == 2 else "<f4", n, off).reshape(height, width)
    depth = depth.astype(np.uint16 if bpp == 2 else np.float32)
    if bpp == 2:
        scale = check_finite(scale, "depth_scale")
        if not 0 < scale <= 1.0:
            raise UploadError(f"depth_scale {scale} must be in (0, 1] metres per unit", 422, "depth_scale")
    else:
        scale = 1.0
    check_depth_values(depth)
    conf = None
    if flags & F_CONF:
        conf = np.frombuffer(body, np.uint8, n, off + n * bpp).reshape(height, width).copy()
    intrinsics = check_intrinsics(list(intr), width, height) if flags & F_INTR else None
    T = check_pose_matrix(list(pose)) if flags & F_POSE else None
    return DepthUpload(seq, stamp, depth, float(scale), conf, intrinsics, T)  # type: ignore[arg-type]


def parse_depth_parts(
    meta_raw: str | bytes,
    depth_data: bytes,
    depth_type: str,
    conf_data: bytes | None,
    *,
    max_seq: int,
    max_pixels: int,
) -> DepthUpload:
    """A depth frame from multipart parts: ``meta`` JSON, ``depth`` (16-bit PNG or raw float32), ``confidence``.

    meta: ``{"seq", "stamp", "depth_scale"?: 0.001, "intrinsics"?: {fx, fy, cx, cy}, "pose"?: [16 numbers],
    "width"?, "height"?}`` (width and height are needed for raw float32 depth).
    """
    try:
        meta = json.loads(meta_raw)
    except (ValueError, UnicodeDecodeError, RecursionError) as err:
        raise UploadError(f"meta is not valid JSON: {err}", 400, "meta") from err
    if not isinstance(meta, dict):
        raise UploadError("meta must be a JSON object", 422, "meta")
    unknown = set(meta) - {"seq", "stamp", "depth_scale", "intrinsics", "pose", "width", "height"}
    if unknown:
        raise UploadError(f"meta has unknown fields: {sorted(unknown)}", 422, "meta")
    for key in ("seq", "stamp"):
        if key not in meta:
            raise UploadError(f"meta is missing {key!r}", 422, key)
    seq = check_seq(meta["seq"], max_seq)
    stamp = check_finite(meta["stamp"], "stamp")
    if depth_data[:8] == b"\x89PNG\r\n\x1a\n":
        depth: NDArray[Any] = decode_png(depth_data, "depth", bit_depth=16, max_pixels=max_pixels)
        scale = check_finite(meta.get("depth_scale", 0.001), "depth_scale")
        if not 0 < scale <= 1.0:
            raise UploadError(f"depth_scale {scale} must be in (0, 1] metres per unit", 422, "depth_scale")
    else:
        if depth_type not in ("application/octet-stream", "application/x-float32"):
            raise UploadError(f"depth part must be a 16-bit PNG or raw float32, got {depth_type!r}", 415, "depth")
        w, h = meta.get("width"), meta.get("height")
        if not (isinstance(w, int) and isinstance(h, int)) or isinstance(w, bool) or isinstance(h, bool):
            raise UploadError("raw float32 depth needs integer meta.width and meta.height", 422, "width")
        check_image_size(w, h, max_pixels, "depth")
        if len(depth_data) != 4 * w * h:
            raise UploadError(f"raw depth of {w}x{h} float32 must be {4 * w * h} bytes, got {len(depth_data)}")
        depth = np.frombuffer(depth_data, "<f4").reshape(h, w).astype(np.float32)
        scale = 1.0
        check_depth_values(depth)
    h, w = depth.shape
    conf = None
    if conf_data is not None and len(conf_data) > 0:
        if conf_data[:8] == b"\x89PNG\r\n\x1a\n":
            conf = decode_png(conf_data, "confidence", bit_depth=8, max_pixels=max_pixels)
        elif len(conf_data) == w * h:
            conf = np.frombuffer(conf_data, np.uint8).reshape(h, w).copy()
        else:
            raise UploadError(f"confidence must be an 8-bit PNG or {w * h} raw bytes", 422, "confidence")
        if conf.shape != depth.shape:
            raise UploadError(f"confidence is {conf.shape[1]}x{conf.shape[0]} but depth is {w}x{h}", 422, "confidence")
    intrinsics = check_intrinsics(meta["intrinsics"], w, h) if meta.get("intrinsics") is not None else None
    T = check_pose_matrix(meta["pose"]) if meta.get("pose") is not None else None
    return DepthUpload(seq, stamp, depth, float(scale), conf, intrinsics, T)  # type: ignore[arg-type]


def decode_depth(payload: bytes) -> DepthUpload:
    """The stored form back (trusted: it was validated on upload)."""
    return parse_depth_binary(payload, max_seq=2**32, max_pixels=2**40)
