"""``lidarslam map3d --plot`` writes the top view, and a capture with device poses gets ``reference.tum``, which
``lidarslam eval ate`` reads as it is (issue 15: both needed hand work). Real subprocesses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lidarslam.io.depth_registry import read_capture
from lidarslam.io.stray import write_stray
from lidarslam.io.tum import read_tum
from lidarslam.sim.depth_camera import synthetic_frames

CLI = [sys.executable, "-m", "lidarslam.cli.main"]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("stray3d")
    capture = root / "room"
    write_stray(capture, synthetic_frames(40, shape=(96, 128), rate_hz=60.0), color_size=(1920, 1440))
    out = root / "run"
    proc = subprocess.run([*CLI, "map3d", str(capture), "--out", str(out), "--rate", "15", "--plot", "--json"],
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return capture, out


def test_reference_tum_holds_the_capture_poses_and_eval_ate_reads_it(run: tuple[Path, Path]) -> None:
    capture, out = run
    ref = read_tum(out / "reference.tum")
    own = read_capture(capture).subsampled(15).reference
    np.testing.assert_allclose(ref.stamps, own.stamps, atol=1e-6)
    np.testing.assert_allclose(ref.poses, own.poses, atol=1e-6)
    proc = subprocess.run([*CLI, "eval", "ate", str(out / "trajectory.tum"), str(out / "reference.tum"), "--json"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    metrics = json.loads((out / "metrics.json").read_text())
    assert result["rmse_m"] == pytest.approx(metrics["ate_rmse_m"], abs=1e-4)  # the figure map3d reports


def test_plot_is_a_top_view_with_the_path(run: tuple[Path, Path]) -> None:
    _, out = run
    img = np.asarray(Image.open(out / "map_trajectory.png").convert("RGB")).astype(int)
    assert img.shape[0] > 400 and img.shape[1] > 400
    coloured = (np.abs(img - img.mean(axis=2, keepdims=True)).sum(axis=2) > 60).mean()  # the height colours
    assert coloured > 0.05
    red = ((img[:, :, 0] > 180) & (img[:, :, 1] < 90) & (img[:, :, 2] < 90)).sum()  # the path (tab:red)
    assert red > 30


def test_a_capture_without_poses_gets_no_reference(tmp_path: Path) -> None:
    """A TUM RGB-D sequence without groundtruth.txt: depth.txt, 16-bit PNGs at 5000 units a metre, its K."""
    capture = tmp_path / "rgbd_dataset_freiburg1_noposes"
    (capture / "depth").mkdir(parents=True)
    lines = ["# depth maps", "# file: noposes", "# timestamp filename"]
    frames = synthetic_frames(8, shape=(120, 160), rate_hz=10.0)
    np.savetxt(capture / "camera-intrinsics.txt", frames[0].K)
    for k, frame in enumerate(frames):
        units = np.where(np.isfinite(frame.depth), frame.depth * 5000.0, 0).round().astype(np.uint16)
        Image.fromarray(units).save(capture / "depth" / f"{k}.png")
        lines.append(f"{100.0 + k / 10:.6f} depth/{k}.png")
    (capture / "depth.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "run"
    proc = subprocess.run([*CLI, "map3d", str(capture), "--out", str(out), "--plot", "--json"], capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert (out / "trajectory.tum").exists() and (out / "map_trajectory.png").exists()
    assert not (out / "reference.tum").exists()
