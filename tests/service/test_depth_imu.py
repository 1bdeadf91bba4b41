"""Depth uploads carrying inertial samples: the binary and multipart layouts, their validation (4xx naming the
field, nothing stored), the session's R_camera_imu, and the pipeline fed frame by frame reaching the offline
mapper's trajectory to the bit, also across a pickled checkpoint."""

from __future__ import annotations

import io
import json
import pickle
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from conftest import depth_session_body, depth_upload
from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.service.app import create_app
from lidarslam.service.client import ImuChunker, imu_chunks
from lidarslam.service.codec import ImuChunk, UploadError, decode_depth, parse_depth_binary
from lidarslam.service.depth_pipeline import DepthPipeline
from lidarslam.service.pipelines import validate_params
from lidarslam.service.settings import Settings
from lidarslam.service.upload_checks import IMU_MAX_LEAD_S, MAX_IMU_SAMPLES
from lidarslam.sim.depth_camera import sweep_imu as synthetic_imu
from lidarslam.sim.depth_camera import synthetic_frames
from lidarslam.types.depth import DepthFrame, ImuSamples

R_TURNED = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # Stray's IMU axes


def sweep_imu(frames: list[DepthFrame], R_camera_imu: np.ndarray) -> ImuSamples:
    """The sweep's exact body rates at 100 Hz in the IMU's axes, gravity plus noise on the accelerometer."""
    return synthetic_imu(frames, R_camera_imu=R_camera_imu, seed=5)


def session_params(frames: list[DepthFrame], R: np.ndarray | None) -> dict[str, Any]:
    params = depth_session_body(frames[0])
    if R is not None:
        params["R_camera_imu"] = R.ravel().tolist()
    return params


# ---------------------------------------------------------------- layouts
def test_binary_roundtrip_with_imu_and_the_old_layout_without() -> None:
    frames = synthetic_frames(3, shape=(8, 12), rate_hz=10.0)
    imu = sweep_imu(frames, R_TURNED)
    chunk = imu_chunks(imu, [f.stamp for f in frames])[1]
    body = depth_upload(1, frames[1], imu=chunk).encode()
    back = decode_depth(body)
    assert back.imu is not None
    for got, want in ((back.imu.stamps, chunk.stamps), (back.imu.accel, chunk.accel), (back.imu.gyro, chunk.gyro)):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(back.depth, depth_upload(1, frames[1]).depth)
    plain = depth_upload(1, frames[1]).encode()
    assert decode_depth(plain).imu is None
    assert body[: len(plain)][6:8] != plain[6:8]  # flags differ (bit4) ...
    assert len(body) == len(plain) + 4 + 56 * len(chunk.stamps)  # ... and the samples follow the frame
    assert int.from_bytes(plain[6:8], "little") & 16 == 0


def test_chunks_partition_the_samples_and_end_with_the_first_after_each_frame() -> None:
    frames = synthetic_frames(6, shape=(8, 12), rate_hz=10.0)
    imu = sweep_imu(frames, np.eye(3))
    stamps = [f.stamp for f in frames]
    chunks = imu_chunks(imu, stamps, history_s=0.02)
    sent = np.concatenate([c.stamps for c in chunks])
    assert np.all(np.diff(sent) > 0)  # nothing sent twice, in order
    np.testing.assert_array_equal(sent, imu.stamps[(imu.stamps > stamps[0] - 0.02) & (imu.stamps <= sent[-1])])
    for c, s in zip(chunks, stamps, strict=True):
        assert c.stamps[-1] > s and c.stamps[-2] <= s  # the first sample after the frame closes its chunk
        assert c.stamps[-1] <= s + IMU_MAX_LEAD_S
    # a frame beyond the samples gets what there is, up to its stamp
    late = ImuChunker(imu).next(float(imu.stamps[-1]) + 0.5)
    assert late.stamps[-1] == imu.stamps[-1] and len(late.stamps) <= MAX_IMU_SAMPLES


# ---------------------------------------------------------------- validation
def bad_binary(chunk: ImuChunk, frame: DepthFrame) -> int | str:
    try:
        parse_depth_binary(depth_upload(0, frame, imu=chunk).encode(), max_seq=2**31, max_pixels=10**6)
    except UploadError as err:
        return err.field or ""
    return 0


def test_bad_samples_are_refused_naming_the_field() -> None:
    frame = synthetic_frames(2, shape=(8, 12), rate_hz=10.0)[1]
    t = frame.stamp - 0.05 + 0.01 * np.arange(6)
    ok = ImuChunk(t, np.tile([0.0, -9.8, 0.0], (6, 1)), np.zeros((6, 3)))
    assert bad_binary(ok, frame) == 0
    nan_accel = ok.accel.copy()
    nan_accel[2, 1] = np.nan
    assert bad_binary(ImuChunk(t, nan_accel, ok.gyro), frame) == "imu.accel"
    assert bad_binary(ImuChunk(t[::-1].copy(), ok.accel, ok.gyro), frame) == "imu.stamps"  # not increasing
    assert bad_binary(ImuChunk(t + 1.0, ok.accel, ok.gyro), frame) == "imu.stamps"  # past the frame + lead
    assert bad_binary(ImuChunk(t - 100.0, ok.accel, ok.gyro), frame) == "imu.stamps"  # long before it
    spin = ok.gyro.copy()
    spin[0, 2] = 100.0  # rad/s: no phone gyro measures that
    assert bad_binary(ImuChunk(t, ok.accel, spin), frame) == "imu.gyro"
    body = depth_upload(0, frame, imu=ok).encode()
    with pytest.raises(UploadError, match="bytes"):
        parse_depth_binary(body[:-8], max_seq=2**31, max_pixels=10**6)  # truncated samples
    many = bytearray(body)
    head = len(depth_upload(0, frame).encode())
    many[head : head + 4] = (MAX_IMU_SAMPLES + 1).to_bytes(4, "little")
    with pytest.raises(UploadError) as err:
        parse_depth_binary(bytes(many), max_seq=2**31, max_pixels=10**6)
    assert err.value.status == 413


@pytest.fixture
def client(settings: Settings) -> TestClient:
    return TestClient(create_app(settings))


def test_api_refuses_bad_imu_with_a_4xx_naming_the_field_and_stores_nothing(client: TestClient) -> None:
    frames = synthetic_frames(2, shape=(48, 64), rate_hz=10.0)
    bad_R = client.post("/api/v1/sessions", json=session_params(frames, np.diag([1.0, 1.0, 2.0])))
    assert bad_R.status_code == 422 and bad_R.json()["field"] == "R_camera_imu"
    bad_sign = client.post("/api/v1/sessions", json={**session_params(frames, None), "imu_accel_sign": 9.81})
    assert bad_sign.status_code == 422 and "imu_accel_sign" in bad_sign.text
    created = client.post("/api/v1/sessions", json=session_params(frames, R_TURNED)).json()
    sid, auth = created["id"], {"Authorization": f"Bearer {created['token']}"}
    url = f"/api/v1/sessions/{sid}/frames"
    f = frames[1]
    t = f.stamp - 0.05 + 0.01 * np.arange(6)
    accel, gyro = np.tile([0.0, -9.8, 0.0], (6, 1)), np.zeros((6, 3))
    late = depth_upload(0, f, imu=ImuChunk(t + 1.0, accel, gyro)).encode()
    res = client.post(url, content=late, headers={**auth, "Content-Type": "application/x-lidarslam-depth"})
    assert res.status_code == 422 and res.json()["field"] == "imu.stamps" and "after" in res.json()["error"]
    mm = np.round(np.nan_to_num(f.depth) * 1000).astype(np.uint16)
    png = io.BytesIO()
    Image.fromarray(mm).save(png, format="PNG")
    depth_part = ("d.png", png.getvalue(), "image/png")
    cases = [
        ({"stamps": t.tolist(), "accel": accel.tolist(), "gyro": gyro[:5].tolist()}, "imu.gyro"),  # 5 rows for 6
        ({"stamps": t.tolist(), "accel": [[0.0, 1.0]] * 6, "gyro": gyro.tolist()}, "imu.accel"),
        ({"stamps": t.tolist(), "accel": accel.tolist(), "gyro": [[0.0, 0.0, "x"]] * 6}, "imu.gyro"),
        ({"stamps": [1e400] * 6, "accel": accel.tolist(), "gyro": gyro.tolist()}, "imu.stamps"),
        ({"stamps": t.tolist(), "accel": [[0.0, 1e3, 0.0]] * 6, "gyro": gyro.tolist()}, "imu.accel"),
        ({"stamps": t.tolist(), "accel": accel.tolist()}, "imu"),
    ]
    for imu, field in cases:
        meta = json.dumps({"seq": 0, "stamp": f.stamp, "imu": imu})
        res = client.post(url, headers=auth, files={"meta": (None, meta), "depth": depth_part})
        assert 400 <= res.status_code < 500 and res.json()["field"] == field, (field, res.text)
    assert client.get(f"/api/v1/sessions/{sid}", headers=auth).json()["frames_received"] == 0
    good = json.dumps({"seq": 0, "stamp": f.stamp, "imu": {"stamps": t.tolist(), "accel": accel.tolist(),
                                                           "gyro": gyro.tolist()}})  # fmt: skip
    res = client.post(url, headers=auth, files={"meta": (None, good), "depth": depth_part})
    assert res.status_code == 200, res.text
    assert client.get(f"/api/v1/sessions/{sid}", headers=auth).json()["frames_received"] == 1


# ---------------------------------------------------------------- the pipeline
def mm_frame(f: DepthFrame) -> DepthFrame:
    """The frame at the millimetre depth a uint16 upload carries (what a Stray or ARKit capture holds anyway)."""
    depth = depth_upload(f.index, f).depth_m()
    return DepthFrame(depth, f.K, f.stamp, f.index, f.confidence, f.T_world_camera)


def test_pipeline_streamed_with_imu_equals_the_offline_mapper_and_resumes_from_a_checkpoint() -> None:
    frames = [mm_frame(f) for f in synthetic_frames(20, shape=(48, 64), rate_hz=10.0, noise_m=0.003, seed=6)]
    imu = sweep_imu(frames, R_TURNED)
    offline = Mapper3D(MapperConfig(), imu=imu)
    for f in frames:
        offline.add_frame(f)
    raw = session_params(frames, R_TURNED)
    params = validate_params(raw.pop("kind"), raw, max_beams=10, max_pixels=10**6)  # as the API stores them
    payloads = [depth_upload(i, f, imu=c).encode()
                for i, (f, c) in enumerate(zip(frames, imu_chunks(imu, [f.stamp for f in frames]), strict=True))]
    pipeline = DepthPipeline(params)
    for i, body in enumerate(payloads[:9]):
        pipeline.add("lsdp-v1", body, seq=i)
    resumed = pickle.loads(pickle.dumps(pipeline))  # the worker's checkpoint
    for p in (pipeline, resumed):
        for i, body in enumerate(payloads[9:], start=9):
            p.add("lsdp-v1", body, seq=i)
        np.testing.assert_array_equal(p.trajectory().poses, offline.trajectory().poses)
    # an Android-convention phone (+9.81 up at rest) says so: the negated readings give the same trajectory
    flipped = [depth_upload(i, f, imu=ImuChunk(c.stamps, -c.accel, c.gyro))
               for i, (f, c) in enumerate(zip(frames, imu_chunks(imu, [f.stamp for f in frames]), strict=True))]
    android = DepthPipeline({**params, "imu_accel_sign": 1})
    for i, up in enumerate(flipped):
        android.add("lsdp-v1", up.encode(), seq=i)
    np.testing.assert_array_equal(android.trajectory().poses, offline.trajectory().poses)
    # without the session's R_camera_imu the samples would be read in the camera's axes: another trajectory
    params.pop("R_camera_imu")
    wrong = DepthPipeline(params)
    for i, body in enumerate(payloads):
        wrong.add("lsdp-v1", body, seq=i)
    assert not np.array_equal(wrong.trajectory().poses, offline.trajectory().poses)
    # frames without samples keep working as before: the mapper without an IMU
    blind = Mapper3D(MapperConfig())
    plain = DepthPipeline(params)
    for i, f in enumerate(frames):
        blind.add_frame(f)
        plain.add("lsdp-v1", depth_upload(i, f).encode(), seq=i)
    np.testing.assert_array_equal(plain.trajectory().poses, blind.trajectory().poses)
