"""Depth images as ROS publishes them: ``sensor_msgs/msg/Image`` (16UC1 mm, 32FC1 m; REP 118) and the compressed
transports of image_transport, decoded to float32 metres.

Compressed transports (image_transport) are depth topics too: ``sensor_msgs/msg/CompressedImage`` on
``<image topic>/compressedDepth`` (compressed_depth_image_transport, ``format`` ``"16UC1; compressedDepth png"``,
``"32FC1; compressedDepth"``, or the bare encoding of old versions: a 12-byte little-endian ``ConfigHeader``,
int32 format + float32 ``depthParam[2]``, then a 16-bit PNG of millimetres, or for 32FC1 of the quantised
inverse depth ``q = A / z + B``, decoded ``z = A / (q - B)``, q = 0 no return) and ``<image topic>/compressed``
(compressed_image_transport, ``"16UC1; png compressed ..."``: the PNG alone). Their camera_info is in the base
image topic's namespace (``/camera/depth/image_raw/compressedDepth`` -> ``/camera/depth/camera_info``). The RVL
codec of newer versions (``"...; compressedDepth rvl"``: uint32 cols, rows, then the RVL stream in place of the PNG)
is decoded too; lossy JPEG is refused with a ReaderError.
"""

from __future__ import annotations

import io
import struct
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ReaderError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
DEPTH_IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)
#: the image_transport sub-topics of an image topic that carry depth
TRANSPORTS = ("compressedDepth", "compressed")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: compressed_depth_image_transport's ConfigHeader: int32 format (INV_DEPTH = 0), float32 depthParam[2]
CONFIG_HEADER = struct.Struct("<iff")
#: encoding -> (little-endian dtype, metres per unit)
DEPTH_ENCODINGS: dict[str, tuple[str, float]] = {"16UC1": ("<u2", 0.001), "32FC1": ("<f4", 1.0)}


def depth_from_image(msg: Any, where: str) -> NDArray[np.float32]:
    """(H, W) float32 metres of a ``sensor_msgs/Image`` (16UC1 mm or 32FC1 m; ``is_bigendian`` and ``step``
    honoured, 0 and NaN mark no return); ReaderError naming ``where`` on anything else."""
    enc = str(msg.encoding)
    if enc not in DEPTH_ENCODINGS:
        raise ReaderError(f"{where}: encoding {enc!r} is not a depth encoding (expected {', '.join(DEPTH_ENCODINGS)})")
    dtype_str, scale = DEPTH_ENCODINGS[enc]
    dtype = np.dtype(dtype_str).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if h < 2 or w < 2:
        raise ReaderError(f"{where}: image is {w}x{h}")
    if step < w * dtype.itemsize:
        raise ReaderError(f"{where}: step {step} is shorter than {w} {enc} pixels ({w * dtype.itemsize} bytes)")
    if data.size < step * h:
        raise ReaderError(f"{where}: {data.size} bytes of data, step {step} x height {h} needs {step * h} (truncated)")
    rows = data[: step * h].reshape(h, step)[:, : w * dtype.itemsize]
    raw = np.ascontiguousarray(rows).view(dtype).reshape(h, w)
    if enc == "16UC1":
        return raw.astype(np.float32) / np.float32(1.0 / scale)
    return raw.astype(np.float32)


def base_topic(topic: str, msgtype: str) -> str:
    """The image topic a transport sub-topic belongs to (``/a/image_raw`` of ``/a/image_raw/compressedDepth``)."""
    head, _, tail = topic.rpartition("/")
    return head if msgtype == COMPRESSED_IMAGE and tail in TRANSPORTS and head else topic


def compressed_format(fmt: str, data: bytes, where: str) -> tuple[str, str]:
    """(depth encoding, codec) of a CompressedImage's ``format`` string; codec ``"png"`` or ``"rvl"`` after a
    ConfigHeader (compressedDepth), ``"plain"`` for compressed_image_transport's bare PNG."""
    encoding, sep, codec = (part.strip() for part in fmt.partition(";"))
    if encoding not in DEPTH_ENCODINGS:
        raise ReaderError(f"{where}: format {fmt!r} is not a depth format (expected 16UC1 or 32FC1 first)")
    if not sep:  # compressed_depth_image_transport before 1.9 wrote the bare encoding: sniff the PNG
        return encoding, "png" if data[CONFIG_HEADER.size : CONFIG_HEADER.size + 8] == PNG_MAGIC else "plain"
    words = codec.split()
    if words[:1] == ["compressedDepth"] and words[1:] in ([], ["png"], ["rvl"]):
        return encoding, (words[1:] or ["png"])[0]
    if words[:2] == ["png", "compressed"] and encoding == "16UC1" and words[2:] in ([], ["16UC1"]):
        return encoding, "plain"
    raise ReaderError(f"{where}: unknown compressed depth format {fmt!r} (expected '16UC1; compressedDepth png', "
                      f"'32FC1; compressedDepth [png|rvl]' or '16UC1; png compressed')")


def _vle_numbers(words: NDArray[np.uint32]) -> NDArray[np.int64]:
    """The numbers of an RVL nibble stream: 4-bit nibbles from the most significant end of each 32-bit word, each
    3 value bits (least significant first) and a continuation bit 0x8; an unfinished last number is dropped."""
    shifts = np.arange(28, -4, -4, dtype=np.uint32)
    nibbles = ((words[:, None] >> shifts) & np.uint32(0xF)).astype(np.int64).ravel()
    ends = (nibbles & 8) == 0
    count = int(ends.sum())
    if count == 0:
        return np.zeros(0, np.int64)
    nibbles = nibbles[: int(np.flatnonzero(ends)[-1]) + 1]
    ends = ends[: nibbles.size]
    number = np.cumsum(ends) - ends  # the number each nibble belongs to
    first = np.concatenate([[0], np.flatnonzero(ends)[:-1] + 1])
    position = np.arange(nibbles.size) - first[number]
    if position.max() > 10:  # 33 bits: no 16-bit delta, a corrupt stream
        raise ValueError(f"a number of {position.max() + 1} nibbles")
    values = (nibbles & 7) << (3 * position)
    return np.bincount(number, weights=values.astype(np.float64), minlength=count).astype(np.int64)


def _rvl_u16(payload: bytes, size: tuple[int, int] | None, where: str) -> NDArray[np.uint16]:
    """(H, W) uint16 of RVL (Wilson 2017, "Fast lossless depth image compression"): uint32 cols, rows, then runs
    ``zeros, nonzeros, zigzag(delta) x nonzeros`` of VLE numbers, each value the previous nonzero plus delta."""
    if len(payload) < 8:
        raise ReaderError(f"{where}: {len(payload)} bytes of RVL, shorter than its 8-byte size (truncated)")
    cols, rows = struct.unpack_from("<II", payload)
    if size is not None and (cols, rows) != size:
        raise ReaderError(f"{where}: image is {cols}x{rows}, its camera_info {size[0]}x{size[1]}")
    if rows == 0 or cols == 0 or rows * cols > 1 << 26:
        raise ReaderError(f"{where}: RVL image size {cols}x{rows} is not an image")
    body = payload[8 : 8 + (len(payload) - 8) // 4 * 4]
    try:
        numbers = _vle_numbers(np.frombuffer(body, "<u4").astype(np.uint32)).tolist()
    except ValueError as err:
        raise ReaderError(f"{where}: RVL stream is corrupt: {err}") from err
    left, k = rows * cols, 0
    runs: list[int] = []  # zeros, nonzeros, zeros, nonzeros ...
    starts: list[int] = []  # where each run's deltas begin in ``numbers``
    while left > 0:
        if k + 1 >= len(numbers):
            raise ReaderError(f"{where}: RVL stream ends {left} pixels short of {cols}x{rows} (truncated)")
        zeros, nonzeros = numbers[k], numbers[k + 1]
        if zeros + nonzeros > left:
            raise ReaderError(f"{where}: RVL run of {zeros} + {nonzeros} pixels overruns the image (corrupt)")
        if k + 2 + nonzeros > len(numbers):
            raise ReaderError(f"{where}: RVL stream ends {left - zeros} pixels short of {cols}x{rows} (truncated)")
        runs += [zeros, nonzeros]
        starts.append(k + 2)
        left -= zeros + nonzeros
        k += 2 + nonzeros
    table = np.asarray(numbers, dtype=np.int64)
    nonzero_counts = np.asarray(runs[1::2], dtype=np.int64)
    index = np.repeat(np.asarray(starts, np.int64) - np.cumsum(nonzero_counts) + nonzero_counts, nonzero_counts)
    zigzag = table[index + np.arange(index.size)]
    deltas = (zigzag >> 1) ^ -(zigzag & 1)
    code = np.zeros(rows * cols, np.uint16)
    is_value = np.repeat(np.tile([False, True], len(runs) // 2), runs)
    code[is_value] = (np.cumsum(deltas) & 0xFFFF).astype(np.uint16)
    return code.reshape(rows, cols)


def _png_u16(data: bytes, size: tuple[int, int] | None, where: str) -> NDArray[np.uint16]:
    """A single-channel 16-bit PNG as (H, W) uint16; its size (W, H) is checked against ``size`` before the pixels
    are decompressed, and Pillow's decompression-bomb guard stays on."""
    from PIL import Image, UnidentifiedImageError

    if data[:8] != PNG_MAGIC:
        raise ReaderError(f"{where}: the payload is not a PNG (starts {data[:8]!r})")
    try:
        with Image.open(io.BytesIO(data), formats=["PNG"]) as img:
            if size is not None and img.size != size:
                raise ReaderError(f"{where}: image is {img.size[0]}x{img.size[1]}, its camera_info {size[0]}x{size[1]}")
            if img.mode not in ("I;16", "I;16B", "I"):
                raise ReaderError(f"{where}: PNG mode {img.mode} is not a single-channel 16-bit depth image")
            raw = np.asarray(img)  # older Pillow opens 16-bit grey as mode I (int32)
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError, Image.DecompressionBombError) as err:
        raise ReaderError(f"{where}: PNG does not decode: {err}") from err
    if raw.dtype != np.uint16 and (raw.min(initial=0) < 0 or raw.max(initial=0) > 65535):
        raise ReaderError(f"{where}: PNG values outside 16 bits")
    return raw.astype(np.uint16, copy=False)


def depth_from_compressed(msg: Any, where: str, size: tuple[int, int] | None = None) -> NDArray[np.float32]:
    """(H, W) float32 metres of a ``sensor_msgs/CompressedImage`` of compressed_depth_image_transport (12-byte
    ConfigHeader + PNG or RVL; 32FC1 as ``A / (q - B)`` of the 16-bit inverse-depth code q, NaN where q = 0) or of
    compressed_image_transport (a 16UC1 millimetre PNG, 0 no return); ``size`` (W, H) from the camera_info."""
    data = bytes(np.asarray(msg.data, dtype=np.uint8))
    encoding, codec = compressed_format(str(msg.format), data, where)
    if codec == "plain":
        return _png_u16(data, size, where).astype(np.float32) / np.float32(1000.0)
    if len(data) <= CONFIG_HEADER.size:
        raise ReaderError(f"{where}: {len(data)} bytes, shorter than the {CONFIG_HEADER.size}-byte ConfigHeader and "
                          f"a {codec.upper()} image (truncated)")
    _, quant_a, quant_b = CONFIG_HEADER.unpack_from(data)
    decode = _png_u16 if codec == "png" else _rvl_u16
    code = decode(data[CONFIG_HEADER.size :], size, where)
    if encoding == "16UC1":
        return code.astype(np.float32) / np.float32(1000.0)
    if not (np.isfinite(quant_a) and np.isfinite(quant_b) and quant_a > 0):
        raise ReaderError(f"{where}: ConfigHeader depthParam ({quant_a}, {quant_b}) cannot dequantise 32FC1 depth")
    a, b = np.float32(quant_a), np.float32(quant_b)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = a / (code.astype(np.float32) - b)
    depth[(code == 0) | ~(depth > 0) | ~np.isfinite(depth)] = np.nan  # q <= B decodes to no depth, not < 0
    return depth.astype(np.float32, copy=False)
