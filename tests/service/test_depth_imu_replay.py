"""``lidarslam replay`` of a Stray capture with imu.csv against a live server: each frame carries its IMU chunk and
the downloaded trajectory.tum is the offline mapper's (all of imu.csv) to the last digit; ``--no-imu`` gives the
mapper without the IMU."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lidarslam.cli.main import main
from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.mapper import Mapper3D
from lidarslam.io.depth_registry import read_capture
from lidarslam.io.stray import STRAY_R_CAMERA_IMU, write_stray
from lidarslam.io.tum import write_tum
from lidarslam.sim.depth_camera import sweep_imu, synthetic_frames


def write_capture(path: Path) -> None:
    """A 20 Hz sweep as a Stray export with a 100 Hz imu.csv in Stray's IMU axes (CoreMotion's accel sign)."""
    frames = synthetic_frames(24, shape=(48, 64), rate_hz=20.0, noise_m=0.003, seed=7)
    shifted = [type(f)(f.depth, f.K, f.stamp + 1000.0, f.index, f.confidence, f.T_world_camera) for f in frames]
    imu = sweep_imu(shifted, before_s=0.03, after_s=0.05, R_camera_imu=STRAY_R_CAMERA_IMU, seed=8)
    write_stray(path, shifted, imu=imu)


def offline_tum(capture: Path, out: Path, *, imu: bool, every: int) -> str:
    cap = read_capture(capture)
    mapper = Mapper3D(MapperConfig(), imu=cap.imu if imu else None)
    for i in range(0, len(cap.frames), every):
        mapper.add_frame(cap.frames[i])
    write_tum(out, mapper.trajectory())
    return out.read_text()


def test_replay_sends_the_imu_and_matches_the_offline_mapper(
    live_server: object, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    url = live_server.url  # type: ignore[attr-defined]
    capture = tmp_path / "sweep"
    write_capture(capture)
    results = {}
    for flags in ([], ["--no-imu"]):
        out = tmp_path / ("no-imu" if flags else "imu")
        args = ["replay", str(capture), "--url", url, "--rate", "0", "--every", "2", "--wait", "--out", str(out)]
        assert main([*args, *flags, "--json"]) == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert summary["frames"] == summary["processed"] == 12 and summary["errors"] == 0
        assert (summary["imu_samples"] == 0) == bool(flags)
        results[bool(flags)] = (out / "trajectory.tum").read_text()
    assert results[False] == offline_tum(capture, tmp_path / "offline-imu.tum", imu=True, every=2)
    assert results[True] == offline_tum(capture, tmp_path / "offline-blind.tum", imu=False, every=2)
    assert results[False] != results[True]
