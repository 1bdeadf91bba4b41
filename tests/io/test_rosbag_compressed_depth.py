"""Compressed depth topics in ROS bags (image_transport's compressedDepth and compressed): exact and quantised
roundtrips through rosbags' writers, hand-built messages of the published byte layout, bad input, a bag mapped."""

from __future__ import annotations

import dataclasses
import io
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from depth_bag_cases import BAGS, edit_message
from PIL import Image

from lidarslam.errors import ReaderError, WriterError
from lidarslam.io.depth_registry import detect_format, read_capture
from lidarslam.io.rosbag.depth import read_depth_rosbag
from lidarslam.io.rosbag.depth_image import COMPRESSED_IMAGE, IMAGE, depth_from_compressed
from lidarslam.io.rosbag.depth_writer import (
    depth_bag_messages,
    depth_typestore,
    encode_compressed_depth,
    write_bag_messages,
    write_depth_rosbag,
)
from lidarslam.sim.depth_camera import synthetic_frames
from lidarslam.types.depth import DepthFrame

EPOCH = 1_700_000_000.0
RAW = "/camera/depth/image_raw"
CDEPTH = f"{RAW}/compressedDepth"
PLAIN = f"{RAW}/compressed"
#: compressed_depth_image_transport's defaults: depth_quantization 100, depth_max 10 m -> A = 100 * 101, B = 1 - A / 10
QUANT_A, QUANT_B = 10100.0, -1009.0


def _frames(n: int = 4, shape: tuple[int, int] = (24, 32)) -> list[DepthFrame]:
    frames = [dataclasses.replace(f, stamp=EPOCH + f.stamp) for f in synthetic_frames(n, shape=shape)]
    holes = frames[1].depth.copy()
    holes[5:9, 10:20] = 0.0  # no return
    holes[0, :4] = 12.0  # beyond compressedDepth's depth_max (10 m): dropped by the publisher
    frames[1] = dataclasses.replace(frames[1], depth=holes)
    return frames


def _mm(depth: np.ndarray, depth_max_m: float = 10.0) -> np.ndarray:
    """What a 16UC1 compressedDepth image holds, in metres as the reader converts it."""
    mm = np.round(depth.astype(np.float64) * 1000.0)
    mm[mm > depth_max_m * 1000.0] = 0
    return mm.astype(np.uint16).astype(np.float32) / np.float32(1000.0)


def _png(code: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(code).save(buf, format="PNG")
    return buf.getvalue()


def _msg(fmt: str, data: bytes) -> Any:
    t = depth_typestore(ros1=False).types
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="cam")
    return t[COMPRESSED_IMAGE](header=header, format=fmt, data=np.frombuffer(data, np.uint8).copy())


@pytest.mark.parametrize("codec", ["png", "rvl"])
@pytest.mark.parametrize(("name", "storage"), BAGS)
def test_16uc1_compressed_depth_roundtrips_exactly(tmp_path: Path, name: str, storage: str, codec: str) -> None:
    frames = _frames()
    path = tmp_path / name
    write_depth_rosbag(path, frames, encoding="16UC1", transport="compressedDepth", storage=storage, codec=codec)
    assert detect_format(path) == "rosbag"
    cap = read_capture(path)
    assert len(cap.frames) == len(frames)
    assert cap.notes[0] == (f"depth {CDEPTH} ({COMPRESSED_IMAGE} '16UC1; compressedDepth {codec}', 32x24), "
                            "K from /camera/depth/camera_info")
    for want, got in zip(frames, cap.frames, strict=True):
        assert got.depth.dtype == np.float32 and np.array_equal(got.depth, _mm(want.depth))
        assert np.array_equal(got.K, want.K)
        assert got.stamp == pytest.approx(want.stamp, abs=5e-7)
    assert cap.frames[1].valid_mask().sum() == frames[1].depth.size - 40 - 4  # the holes and the 12 m pixels


@pytest.mark.parametrize("codec", ["png", "rvl"])
def test_32fc1_compressed_depth_within_the_inverse_depth_quantisation(tmp_path: Path, codec: str) -> None:
    frames = _frames()
    write_depth_rosbag(tmp_path / "f.bag", frames, encoding="32FC1", transport="compressedDepth", codec=codec)
    cap = read_depth_rosbag(tmp_path / "f.bag")
    for want, got in zip(frames, cap.frames, strict=True):
        z = want.depth.astype(np.float64)
        keep = (z > 0) & (z < 10.0)
        assert np.array_equal(np.isnan(got.depth), ~keep)  # no return and beyond depth_max: NaN (REP 118)
        err = got.depth[keep].astype(np.float64) - z[keep]
        # q = trunc(A / z + B) rounds the inverse depth down: z' = A / (q - B) in [z, z + z^2 / (A - z)]
        bound = z[keep] ** 2 / (QUANT_A - z[keep])
        assert np.all(err >= -1e-6 * z[keep]) and np.all(err <= bound + 1e-6 * z[keep])
        assert 0.5 * bound.max() < np.abs(err).max()  # a real quantisation step (~0.5 mm at 2.3 m), not lossless
    # the published byte layout: ConfigHeader <iff (INV_DEPTH = 0, A, B) then the PNG
    _, data = encode_compressed_depth(frames[0].depth, "32FC1")
    assert struct.unpack("<iff", data[:12]) == (0, QUANT_A, QUANT_B) and data[12:20] == b"\x89PNG\r\n\x1a\n"


def test_a_hand_built_compressed_depth_message_decodes_as_published() -> None:
    codes = np.array([[0, 1, 9091], [19191, 65535, 2000]], np.uint16)
    header = struct.pack("<iff", 0, QUANT_A, QUANT_B)
    depth = depth_from_compressed(_msg("32FC1; compressedDepth", header + _png(codes)), "m")
    want = QUANT_A / (codes.astype(np.float64) - QUANT_B)
    assert np.isnan(depth[0, 0])
    np.testing.assert_allclose(depth.ravel()[1:], want.ravel()[1:], rtol=1e-6)
    assert depth[0, 2] == pytest.approx(1.0, abs=1e-6) and depth[1, 0] == pytest.approx(0.5, abs=1e-6)
    for fmt in ("16UC1; compressedDepth png", "16UC1", "16UC1; compressedDepth"):  # the last two: old versions
        mm = depth_from_compressed(_msg(fmt, struct.pack("<iff", 0, 0.0, 0.0) + _png(codes)), "m")
        assert np.array_equal(mm, codes.astype(np.float32) / np.float32(1000.0))
    for fmt in ("16UC1; png compressed ", "16UC1; png compressed 16UC1", "16UC1"):  # compressed_image_transport
        assert np.array_equal(depth_from_compressed(_msg(fmt, _png(codes)), "m"), codes / np.float32(1000.0))


def test_a_hand_built_rvl_message_decodes_as_published() -> None:
    # pixels 0 0 5 7: VLE numbers zeros 2, nonzeros 2, zigzag(+5) = 10, zigzag(+2) = 4 -> nibbles 2 2 (8|2) 1 4,
    # packed from the top of one little-endian uint32 word: 0x22A14000
    rvl = struct.pack("<II", 2, 2) + struct.pack("<I", 0x22A14000)
    header = struct.pack("<iff", 0, 0.0, 0.0)
    mm = depth_from_compressed(_msg("16UC1; compressedDepth rvl", header + rvl), "m", (2, 2))
    assert np.array_equal(mm, np.array([[0, 0], [5, 7]], np.float32) / np.float32(1000.0))
    assert encode_compressed_depth(np.array([[0, 0], [0.005, 0.007]]), "16UC1", codec="rvl")[1] == header + rvl
    # a sawtooth with holes, deltas of both signs and of 1..6 nibbles
    rng = np.random.default_rng(5)
    code = rng.integers(1, 65536, (40, 50)).astype(np.uint16)
    code[rng.random(code.shape) < 0.3] = 0
    code[:3] = 0
    fmt, data = encode_compressed_depth(code / 1000.0, "16UC1", codec="rvl", depth_max_m=66.0)
    assert np.array_equal(depth_from_compressed(_msg(fmt, data), "m", (50, 40)), code / np.float32(1000.0))


def test_plain_png_compressed_topic(tmp_path: Path) -> None:
    frames = _frames(3)
    write_depth_rosbag(tmp_path / "p2", frames, transport="compressed")
    cap = read_depth_rosbag(tmp_path / "p2")
    assert cap.notes[0].startswith(f"depth {PLAIN} ({COMPRESSED_IMAGE} '16UC1; png compressed '")
    for want, got in zip(frames, cap.frames, strict=True):
        assert np.array_equal(got.depth, _mm(want.depth, depth_max_m=65.535))  # no depth_max filter here
    with pytest.raises(WriterError, match="32FC1 needs compressedDepth"):
        write_depth_rosbag(tmp_path / "x2", frames, encoding="32FC1", transport="compressed")
    with pytest.raises(WriterError, match="transport 'theora'"):
        write_depth_rosbag(tmp_path / "y2", frames, transport="theora")


def _huge_png() -> bytes:
    """A PNG header claiming 100000 x 100000 16-bit pixels (a decompression bomb)."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    ihdr = struct.pack(">IIBBBBB", 100_000, 100_000, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


@pytest.mark.parametrize("ros1", [True, False])
def test_bad_compressed_messages_name_topic_and_message_index(tmp_path: Path, ros1: bool) -> None:
    frames = _frames(12)
    msgs = depth_bag_messages(frames, ros1=ros1, transport="compressedDepth")
    good = bytes(next(m for tp, _, _, m in msgs if tp == CDEPTH).data)
    small = encode_compressed_depth(frames[0].depth[:, :16], "16UC1")[1]
    grey8 = struct.pack("<iff", 0, 0.0, 0.0) + _png(np.zeros((24, 32), np.uint8))
    rvl = encode_compressed_depth(frames[5].depth, "16UC1", codec="rvl")[1]
    rvl_cut = rvl[: len(rvl) // 2]
    bad = {1: {"data": np.frombuffer(good[:8], np.uint8)},  # a truncated ConfigHeader
           2: {"data": np.frombuffer(good[:12] + good[12:60], np.uint8)},  # a PNG cut short
           3: {"data": np.frombuffer(good[:12] + b"GIF89a" + good[18:], np.uint8)},  # not a PNG
           4: {"format": "16UC1; compressedDepth zstd"},
           5: {"format": "16UC1; compressedDepth rvl", "data": np.frombuffer(rvl_cut, np.uint8)},
           6: {"data": np.frombuffer(small, np.uint8)},  # another size than its camera_info
           7: {"format": "32FC1; compressedDepth png", "data": np.frombuffer(struct.pack("<iff", 0, 0.0, 0.0)
                                                                             + good[12:], np.uint8)},
           8: {"data": np.frombuffer(grey8, np.uint8)},
           9: {"format": "bgr8; jpeg compressed bgr8"},
           10: {"data": np.frombuffer(good[:12] + _huge_png(), np.uint8)},
           # zeros 7 (nibble 7), nonzeros 4095 (nibbles F F F 7) of a 32x24 image
           11: {"format": "16UC1; compressedDepth rvl",
                "data": np.frombuffer(good[:12] + struct.pack("<III", 32, 24, 0x7FFF7000), np.uint8)}}
    for k, change in bad.items():
        msgs = edit_message(msgs, CDEPTH, k, **change)
    bag = tmp_path / ("bad.bag" if ros1 else "bad2")
    write_bag_messages(bag, msgs)
    cap = read_depth_rosbag(bag)
    assert np.array_equal(cap.frames[0].depth, _mm(frames[0].depth))
    where = rf"message {{}} on {CDEPTH}: "
    expected = {1: r"8 bytes, shorter than the 12-byte ConfigHeader and a PNG image \(truncated\)",
                2: r"PNG does not decode",
                3: r"the payload is not a PNG",
                4: r"unknown compressed depth format '16UC1; compressedDepth zstd'",
                5: r"RVL stream ends \d+ pixels short of 32x24 \(truncated\)",
                6: r"image is 16x24, its camera_info 32x24",
                7: r"ConfigHeader depthParam \(0.0, 0.0\) cannot dequantise 32FC1",
                8: r"PNG mode L is not a single-channel 16-bit depth image",
                9: r"format 'bgr8; jpeg compressed bgr8' is not a depth format",
                10: r"PNG does not decode: .*decompression bomb",  # Pillow's guard, before any pixel is inflated
                11: r"RVL run of 7 \+ 4095 pixels overruns the image \(corrupt\)"}
    for k, message in expected.items():
        with pytest.raises(ReaderError, match=where.format(k) + message):
            cap.frames[k]


def test_transport_choice_camera_info_namespace_and_colour_topics(tmp_path: Path) -> None:
    frames = _frames(3)
    raw = depth_bag_messages(frames, ros1=True)
    cdepth = [m for m in depth_bag_messages(frames, ros1=True, transport="compressedDepth") if m[1] == COMPRESSED_IMAGE]
    plain = [m for m in depth_bag_messages(frames, ros1=True, transport="compressed") if m[1] == COMPRESSED_IMAGE]
    write_bag_messages(tmp_path / "all.bag", sorted(raw + cdepth + plain, key=lambda m: m[2]))
    assert read_depth_rosbag(tmp_path / "all.bag").notes[0].startswith(f"depth {RAW} (16UC1")  # the raw image first
    lossy = [m for m in raw if m[1] != IMAGE]
    write_bag_messages(tmp_path / "two.bag", sorted(lossy + cdepth + plain, key=lambda m: m[2]))
    assert read_depth_rosbag(tmp_path / "two.bag").notes[0].startswith(f"depth {CDEPTH} ")  # then compressedDepth
    cap = read_depth_rosbag(tmp_path / "two.bag", depth_topic=PLAIN)
    assert np.array_equal(cap.frames[2].depth, _mm(frames[2].depth, depth_max_m=65.535))
    # a JPEG colour stream is not a depth topic; a second camera's compressedDepth is another candidate
    colour = [(tp.replace("/camera/depth/", "/camera/color/"), typ, t, dataclasses.replace(m, format="bgr8; jpeg "
              "compressed bgr8")) for tp, typ, t, m in plain]
    write_bag_messages(tmp_path / "colour.bag", sorted(lossy + cdepth + colour, key=lambda m: m[2]))
    assert read_depth_rosbag(tmp_path / "colour.bag").notes[0].startswith(f"depth {CDEPTH} ")
    write_bag_messages(tmp_path / "onlycolour.bag", sorted(lossy + colour, key=lambda m: m[2]))
    with pytest.raises(ReaderError, match=r"onlycolour\.bag: a depth capture is a folder .* or a depth ROS bag"):
        detect_format(tmp_path / "onlycolour.bag")  # a robot's JPEG camera does not make its bag a depth capture
    with pytest.raises(ReaderError, match=r"no 16UC1/32FC1 depth image topic; image topics: "
                                          r"/camera/color/image_raw/compressed \(bgr8\)"):
        read_depth_rosbag(tmp_path / "onlycolour.bag")
    write_bag_messages(tmp_path / "plain.bag", sorted(lossy + plain, key=lambda m: m[2]))
    assert detect_format(tmp_path / "plain.bag") == "rosbag"  # a 16UC1 png on /compressed is depth
    second = [(tp.replace("/camera/depth/", "/camera/aligned/"), typ, t, m) for tp, typ, t, m in cdepth]
    write_bag_messages(tmp_path / "cams.bag", sorted(lossy + cdepth + second, key=lambda m: m[2]))
    with pytest.raises(ReaderError, match=r"several depth image topics \(/camera/aligned/image_raw/compressedDepth, "
                                          rf"{CDEPTH}\); choose one with depth_topic="):
        read_depth_rosbag(tmp_path / "cams.bag")
    write_bag_messages(tmp_path / "noinfo.bag", cdepth)
    with pytest.raises(ReaderError, match=rf"no sensor_msgs/msg/CameraInfo on /camera/depth/camera_info for {CDEPTH}"):
        read_depth_rosbag(tmp_path / "noinfo.bag")


def test_a_compressed_depth_bag_maps_end_to_end(tmp_path: Path) -> None:
    from lidarslam.depth3d.config import MapperConfig
    from lidarslam.depth3d.pipeline import run_capture
    from lidarslam.experiments.depth_run import evaluate_run

    frames = [dataclasses.replace(f, stamp=EPOCH + f.stamp) for f in synthetic_frames(30, noise_m=0.002, seed=3)]
    path = tmp_path / "cd"
    write_depth_rosbag(path, frames, encoding="32FC1", transport="compressedDepth", storage="mcap",
                       odometry_topic="/ground_truth")
    cap = read_capture(path)
    metrics = evaluate_run(run_capture(cap, MapperConfig(), use_imu=False), cap)  # against the bag's /ground_truth
    assert metrics["lost_frames"] == 0 and metrics["ate_pairs"] == len(frames)
    assert metrics["ate_rmse_m"] < 0.01  # 0.77 cm, as the raw 32FC1 bag without an IMU (test_rosbag_depth.py)


@pytest.mark.parametrize(("encoding", "codec"), [("16UC1", "png"), ("32FC1", "png"), ("16UC1", "rvl"),
                                                 ("32FC1", "rvl")])
def test_mutated_payloads_decode_or_fail_cleanly(encoding: str, codec: str) -> None:
    """Truncated and byte-flipped compressedDepth payloads either decode to an image of the camera_info's size or
    raise a ReaderError: nothing else escapes Pillow or the RVL decoder."""
    import random

    depth = _frames(2)[1].depth  # with holes and pixels beyond depth_max
    fmt, original = encode_compressed_depth(depth, encoding, codec=codec)
    rng = random.Random(f"{encoding}-{codec}")
    outcomes = {"read": 0, "refused": 0}
    for k in range(150):
        buf = bytearray(original[: rng.randrange(len(original))] if k % 3 == 0 else original)
        for _ in range(0 if k % 3 == 0 else rng.randint(1, 6)):
            buf[rng.randrange(len(buf))] = rng.randrange(256)
        try:
            got = depth_from_compressed(_msg(fmt, bytes(buf)), f"payload {k}", (32, 24))
            assert got.shape == (24, 32) and got.dtype == np.float32
            outcomes["read"] += 1
        except ReaderError as err:
            assert str(err).startswith(f"payload {k}: ")
            outcomes["refused"] += 1
    assert outcomes["refused"] > 0
