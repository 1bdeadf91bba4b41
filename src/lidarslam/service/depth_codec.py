"""Depth frame uploads: parse and validate what clients send (binary or multipart with a 16-bit PNG or raw
float32) and the compact binary stored form.

Depth frame, binary (``application/x-lidarslam-depth``, also the stored form, encoding ``lsdp-v1``)::

    0      4     magic b"LSDP"
    4      2     version u16 = 1
    6      2     flags u16: bit0 pose, bit1 confidence, bit2 intrinsics, bit3 depth is uint16 (else float32),
                 bit4 inertial samples
    8      4     seq u32
    12     4     width u32
    16     4     height u32
    20     8     stamp f64, seconds
    28     8     depth_scale f64, metres per unit of uint16 depth (e.g. 0.001 for millimetres)
    36     32    fx, fy, cx, cy f64, pixels (used when bit2 is set; else the session's intrinsics)
    68     128   T_world_camera 4x4 f64 row-major (device pose; used when bit0 is set)
    196    ...   depth, width*height f32 metres or u16 units, row-major
    ...    ...   confidence, width*height u8 (0 low, 1 medium, 2 high) when bit1 is set
    ...    4     imu count N u32, when bit4 is set; then
    ...    56*N  N rows of 7 f64: stamp s, accel x y z m/s², gyro x y z rad/s (device IMU frame)

The inertial samples are those since the previous frame's, up to the first one after this frame's stamp (the
mapper's prior integrates the gyro to the frame's stamp, so it needs the sample after it; at most
``IMU_MAX_LEAD_S`` past the stamp). The session's ``R_camera_imu`` takes them into the camera frame.
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.service.upload_checks import (
    MAX_ABS_RANGE_M,
    MAX_IMU_SAMPLES,
    UploadError,
    check_finite,
    check_imu_samples,
    check_intrinsics,
    check_pose_matrix,
    check_seq,
    parse_json_bounded,
)

DEPTH_MAGIC = b"LSDP"
DEPTH_HEADER = struct.Struct("<4sHHIIIdd4d16d")
DEPTH_ENCODING = "lsdp-v1"
F_POSE, F_CONF, F_INTR, F_U16, F_IMU = 1, 2, 4, 8, 16
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
IMU_COUNT = struct.Struct("<I")
META_MAX_NODES = 7 * MAX_IMU_SAMPLES + 256  # the imu rows, a pose, intrinsics and the scalars


@dataclass(frozen=True, eq=False)
class ImuChunk:
    """A frame's inertial samples: stamps (N,) s, accel (N, 3) m/s², gyro (N, 3) rad/s, all float64, in the
    device's IMU frame (:class:`lidarslam.types.depth.ImuSamples` without the session's R_camera_imu)."""

    stamps: NDArray[np.float64]
    accel: NDArray[np.float64]
    gyro: NDArray[np.float64]

    def encode(self) -> bytes:
        rows = np.column_stack([self.stamps, self.accel, self.gyro]).astype("<f8")
        return IMU_COUNT.pack(len(self.stamps)) + rows.tobytes()


def imu_from_json(value: Any, frame_stamp: float) -> ImuChunk:
    """``meta.imu`` of a multipart upload: ``{"stamps": [N], "accel": [[x, y, z]] * N, "gyro": [[x, y, z]] * N}``."""
    if not isinstance(value, dict) or set(value) != {"stamps", "accel", "gyro"}:
        raise UploadError("meta.imu must be an object with exactly stamps, accel and gyro", 422, "imu")
    arrays = []
    for key, width in (("stamps", 0), ("accel", 3), ("gyro", 3)):
        rows = value[key]
        if not isinstance(rows, list):
            raise UploadError(f"imu.{key} must be a list", 422, f"imu.{key}")
        if len(rows) > MAX_IMU_SAMPLES:
            raise UploadError(f"imu.{key} has {len(rows)} samples, the limit is {MAX_IMU_SAMPLES} a frame", 413,
                              f"imu.{key}")
        flat = rows if width == 0 else [r for r in rows if isinstance(r, list) and len(r) == width]
        if len(flat) != len(rows):
            raise UploadError(f"imu.{key} must be a list of [x, y, z] rows", 422, f"imu.{key}")
        vals = flat if width == 0 else [v for r in flat for v in r]
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in vals):
            raise UploadError(f"imu.{key} must hold numbers only", 422, f"imu.{key}")
        try:
            arr = np.array(vals, dtype=np.float64) if vals else np.zeros(0)
        except OverflowError as err:  # an integer beyond float64
            raise UploadError(f"imu.{key} holds a number beyond float64", 422, f"imu.{key}") from err
        arrays.append(arr if width == 0 else arr.reshape(-1, 3))
    stamps, accel, gyro = arrays
    check_imu_samples(stamps, accel, gyro, frame_stamp)
    return ImuChunk(stamps, accel, gyro)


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
    imu: ImuChunk | None = None

    def depth_m(self) -> NDArray[np.float32]:
        """(H, W) float32 metres. uint16 depth is divided by the units per metre (1000 for millimetres), which
        rounds once, as the capture readers do: a millimetre PNG uploaded maps to the bit as it does offline."""
        if self.depth.dtype == np.uint16:
            units_per_m = np.float32(1.0 / self.depth_scale)
            return (self.depth.astype(np.float32) / units_per_m).astype(np.float32)
        return self.depth.astype(np.float32)

    def encode(self) -> bytes:
        u16 = self.depth.dtype == np.uint16
        flags = (
            (F_POSE if self.pose is not None else 0)
            | (F_CONF if self.confidence is not None else 0)
            | (F_INTR if self.intrinsics is not None else 0)
            | (F_U16 if u16 else 0)
            | (F_IMU if self.imu is not None else 0)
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
        if self.imu is not None:
            parts.append(self.imu.encode())
        return b"".join(parts)


def png_header(data: bytes, name: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR, read before decoding anything."""
    if len(data) < 33 or data[:8] != PNG_MAGIC or data[12:16] != b"IHDR":
        raise UploadError(f"{name} is not a PNG image", 415, name)
    width, height, bit_depth, colour = struct.unpack(">IIBB", data[16:26])
    if zlib.crc32(data[12:29]) & 0xFFFFFFFF != struct.unpack(">I", data[29:33])[0]:
        raise UploadError(f"{name}: PNG header checksum is wrong (corrupted upload?)", 400, name)
    return width, height, bit_depth, colour


def png_ihdr_sizes(data: bytes) -> list[tuple[int, int]]:
    """(width, height) of every IHDR chunk before the image data: a PNG has one, but Pillow decodes at the last
    one it meets, so a second IHDR would get an image past a check of the first. Walks chunk headers only."""
    sizes = []
    off = 8
    while off + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[off : off + 8])
        if kind == b"IHDR" and length >= 8 and off + 16 <= len(data):
            sizes.append(struct.unpack(">II", data[off + 8 : off + 16]))
        if kind in (b"IDAT", b"IEND"):
            break
        off += 12 + length
    return sizes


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
    sizes = png_ihdr_sizes(data)
    for w, h in sizes[1:]:
        if w * h > max_pixels:
            raise UploadError(f"{name}: a second IHDR chunk says {w}x{h} = {w * h} pixels; the limit is {max_pixels}",
                              413, name)  # fmt: skip
    if len(sizes) > 1:
        raise UploadError(f"{name}: PNG has {len(sizes)} IHDR chunks; a PNG has exactly one", 400, name)
    if colour != 0 or depth != bit_depth:
        raise UploadError(
            f"{name} must be a {bit_depth}-bit greyscale PNG, got bit depth {depth} colour type {colour}", 415, name
        )
    # Not Image.MAX_IMAGE_PIXELS: it is process-wide, the readers of io/ share it; the size Pillow will decode at
    # is checked here instead, after it read the header chunks and before it decodes anything.
    try:
        with Image.open(io.BytesIO(data)) as img:
            if img.size != (width, height):  # what Pillow will decode, checked before it decodes anything
                raise UploadError(f"{name}: PNG decodes at {img.size[0]}x{img.size[1]}, its IHDR says "
                                  f"{width}x{height}", 400, name)  # fmt: skip
            img.load()
            arr = np.asarray(img)
    except UploadError:
        raise
    except Exception as err:  # PIL raises many types for corrupt streams
        raise UploadError(f"{name}: PNG cannot be decoded ({err})", 400, name) from err
    if arr.shape != (height, width):
        raise UploadError(f"{name}: decoded to shape {arr.shape}, header said {height}x{width}", 400, name)
    return arr.astype(np.uint16 if bit_depth == 16 else np.uint8)


def check_depth_scale(value: Any) -> float:
    """The metres per unit of uint16 depth: finite, in (0, 1]."""
    scale = check_finite(value, "depth_scale")
    if not 0 < scale <= 1.0:
        raise UploadError(f"depth_scale {scale} must be in (0, 1] metres per unit", 422, "depth_scale")
    return scale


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
    if flags & ~(F_POSE | F_CONF | F_INTR | F_U16 | F_IMU):
        raise UploadError(f"binary depth flags {flags:#x} has unknown bits")
    check_seq(seq, max_seq)
    check_image_size(width, height, max_pixels, "depth")
    bpp = 2 if flags & F_U16 else 4
    n = width * height
    expected = DEPTH_HEADER.size + n * bpp + (n if flags & F_CONF else 0)
    imu_count = 0
    if flags & F_IMU:
        if len(body) < expected + IMU_COUNT.size:
            raise UploadError(f"binary {width}x{height} depth frame with imu ends before its imu count", 400, "imu")
        imu_count = IMU_COUNT.unpack_from(body, expected)[0]
        if imu_count > MAX_IMU_SAMPLES:
            raise UploadError(f"imu has {imu_count} samples, the limit is {MAX_IMU_SAMPLES} a frame", 413,
                              "imu.stamps")
        expected += IMU_COUNT.size + 56 * imu_count
    if len(body) != expected:
        raise UploadError(f"binary {width}x{height} depth frame must be {expected} bytes, got {len(body)}")
    stamp = check_finite(stamp, "stamp")
    off = DEPTH_HEADER.size
    depth = np.frombuffer(body, "<u2" if bpp == 2 else "<f4", n, off).reshape(height, width)
    depth = depth.astype(np.uint16 if bpp == 2 else np.float32)
    scale = check_depth_scale(scale) if bpp == 2 else 1.0
    check_depth_values(depth)
    conf = None
    if flags & F_CONF:
        conf = np.frombuffer(body, np.uint8, n, off + n * bpp).reshape(height, width).copy()
    intrinsics = check_intrinsics(list(intr), width, height) if flags & F_INTR else None
    T = check_pose_matrix(list(pose)) if flags & F_POSE else None
    imu = None
    if flags & F_IMU:
        rows = np.frombuffer(body, "<f8", 7 * imu_count, expected - 56 * imu_count).reshape(imu_count, 7)
        rows = rows.astype(np.float64)
        imu = ImuChunk(rows[:, 0].copy(), rows[:, 1:4].copy(), rows[:, 4:7].copy())
        check_imu_samples(imu.stamps, imu.accel, imu.gyro, stamp)
    return DepthUpload(seq, stamp, depth, float(scale), conf, intrinsics, T, imu)  # type: ignore[arg-type]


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
    "width"?, "height"?, "imu"?: {"stamps", "accel", "gyro"}}`` (width and height are needed for raw float32
    depth; imu: :func:`imu_from_json`).
    """
    meta = parse_json_bounded(meta_raw, META_MAX_NODES, "meta")
    if not isinstance(meta, dict):
        raise UploadError("meta must be a JSON object", 422, "meta")
    unknown = set(meta) - {"seq", "stamp", "depth_scale", "intrinsics", "pose", "width", "height", "imu"}
    if unknown:
        raise UploadError(f"meta has unknown fields: {sorted(unknown)}", 422, "meta")
    for key in ("seq", "stamp"):
        if key not in meta:
            raise UploadError(f"meta is missing {key!r}", 422, key)
    seq = check_seq(meta["seq"], max_seq)
    stamp = check_finite(meta["stamp"], "stamp")
    if depth_data[:8] == PNG_MAGIC:
        depth: NDArray[Any] = decode_png(depth_data, "depth", bit_depth=16, max_pixels=max_pixels)
        scale = check_depth_scale(meta.get("depth_scale", 0.001))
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
        if conf_data[:8] == PNG_MAGIC:
            conf = decode_png(conf_data, "confidence", bit_depth=8, max_pixels=max_pixels)
        elif len(conf_data) == w * h:
            conf = np.frombuffer(conf_data, np.uint8).reshape(h, w).copy()
        else:
            raise UploadError(f"confidence must be an 8-bit PNG or {w * h} raw bytes", 422, "confidence")
        if conf.shape != depth.shape:
            raise UploadError(f"confidence is {conf.shape[1]}x{conf.shape[0]} but depth is {w}x{h}", 422, "confidence")
    intrinsics = check_intrinsics(meta["intrinsics"], w, h) if meta.get("intrinsics") is not None else None
    T = check_pose_matrix(meta["pose"]) if meta.get("pose") is not None else None
    imu = imu_from_json(meta["imu"], stamp) if meta.get("imu") is not None else None
    return DepthUpload(seq, stamp, depth, float(scale), conf, intrinsics, T, imu)  # type: ignore[arg-type]


def decode_depth(payload: bytes) -> DepthUpload:
    """The stored form back, read as it was stored: it passed :func:`parse_depth_binary`'s checks on upload, so
    nothing is checked again (the values are those the checks returned)."""
    vals = DEPTH_HEADER.unpack_from(payload)
    flags, seq, width, height, stamp, scale = vals[2:8]
    u16, n, off = bool(flags & F_U16), width * height, DEPTH_HEADER.size
    bpp = 2 if u16 else 4
    depth = np.frombuffer(payload, "<u2" if u16 else "<f4", n, off).reshape(height, width)
    depth = depth.astype(np.uint16 if u16 else np.float32)
    end = off + n * bpp
    conf = None
    if flags & F_CONF:
        conf = np.frombuffer(payload, np.uint8, n, end).reshape(height, width).copy()
        end += n
    intrinsics = tuple(float(v) for v in vals[8:12]) if flags & F_INTR else None
    T = np.asarray(vals[12:28], dtype=np.float64).reshape(4, 4) if flags & F_POSE else None
    imu = None
    if flags & F_IMU:
        count = IMU_COUNT.unpack_from(payload, end)[0]
        rows = np.frombuffer(payload, "<f8", 7 * count, end + IMU_COUNT.size).reshape(count, 7).astype(np.float64)
        imu = ImuChunk(rows[:, 0].copy(), rows[:, 1:4].copy(), rows[:, 4:7].copy())
    return DepthUpload(seq, float(stamp), depth, float(scale) if u16 else 1.0, conf, intrinsics, T, imu)  # type: ignore[arg-type]
