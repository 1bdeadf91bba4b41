"""A bad frame (corrupt, truncated, wrong size) does not end a run: it is skipped, named and counted."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lidarslam.cli.main import main
from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.pipeline import run_capture
from lidarslam.errors import ConfigError, ReaderError
from lidarslam.experiments.depth_run import evaluate_run
from lidarslam.io.depth_registry import read_capture
from lidarslam.io.stray import write_stray
from lidarslam.sim.depth_camera import synthetic_frames

BAD = {5: "corrupt", 11: "truncated", 17: "wrong size"}


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("bad") / "room"
    write_stray(root, synthetic_frames(24, shape=(96, 128), rate_hz=60.0), color_size=(1920, 1440))
    depth = root / "depth"
    (depth / "000005.png").write_bytes(b"not a png at all" * 10)
    data = (depth / "000011.png").read_bytes()
    (depth / "000011.png").write_bytes(data[: len(data) // 2])
    Image.fromarray(np.full((48, 64), 1500, np.uint16)).save(depth / "000017.png")
    return root


def test_skip_leaves_the_bad_frames_out_and_names_them(capture: Path) -> None:
    warnings: list[str] = []
    cap = read_capture(capture)
    result = run_capture(cap, MapperConfig(), warn=warnings.append)
    assert [i for i, _ in result.bad_frames] == sorted(BAD)
    assert len(warnings) == 3 and all(f"frame {i} " in w for i, w in zip(sorted(BAD), warnings, strict=True))
    assert "000017.png" in warnings[2] and "64x48" in warnings[2]
    est = result.mapper.trajectory()
    assert len(est) == 24 - 3
    metrics = evaluate_run(result, cap)
    assert metrics["bad_frames"] == 3 and metrics["frames"] == 24
    assert metrics["ate_rmse_m"] < 0.02
    assert sum("skipped" in n for n in metrics["notes"]) == 3
    assert metrics["clouds_estimate"]  # the sampled pairs are found by stamp, the gaps left out


def test_fail_raises_the_first_bad_frame(capture: Path) -> None:
    with pytest.raises(ReaderError, match=r"000005\.png"):
        run_capture(read_capture(capture), MapperConfig(), on_bad_frame="fail")
    with pytest.raises(ConfigError, match="on_bad_frame"):
        run_capture(read_capture(capture), MapperConfig(), on_bad_frame="ignore")  # type: ignore[arg-type]


def test_map3d_writes_the_run_folder_despite_bad_frames(capture: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["map3d", str(capture), "--out", str(tmp_path / "run"), "--json"]) == 0
    captured = capsys.readouterr()
    assert captured.err.count("warning: frame ") == 3 and "frame 11 of room skipped" in captured.err
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["bad_frames"] == 3
    assert (tmp_path / "run" / "map.ply").exists() and (tmp_path / "run" / "trajectory.tum").exists()
    assert main(["map3d", str(capture), "--out", str(tmp_path / "failed"), "--on-bad-frame", "fail"]) == 1
    assert "000005.png" in capsys.readouterr().err
    assert not (tmp_path / "failed").exists()
    assert main(["map3d", str(capture), "--out", str(tmp_path / "x"), "--on-bad-frame", "maybe"]) == 1
