"""``lidarslam map3d`` makes the map at the reference's poses and its crispness on a second thread while it scores
the run (cli/map3d._maps_and_metrics): the maps and metrics.json's figures, keys in their order, are those of
``reference_maps`` and ``evaluate_run`` one after the other."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidarslam.cli.map3d import _maps_and_metrics
from lidarslam.depth3d.config import MapperConfig
from lidarslam.depth3d.pipeline import run_capture
from lidarslam.experiments.depth_run import evaluate_run, reference_maps
from lidarslam.io.depth_registry import read_capture
from lidarslam.io.stray import write_stray
from lidarslam.sim.depth_camera import synthetic_frames


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("threaded") / "room"
    write_stray(root, synthetic_frames(30, shape=(96, 128), rate_hz=30.0), color_size=(1920, 1440))
    return root


@pytest.mark.parametrize("mode", ["default", "seed"])
def test_the_same_maps_and_metrics_as_one_after_the_other(capture: Path, mode: str) -> None:
    cap = read_capture(capture)
    result = run_capture(cap, MapperConfig(mode=mode))
    own, at_reference = reference_maps(result.mapper, cap.reference)
    expected = evaluate_run(result, cap, maps=(own, at_reference))
    got_own, got_reference, got = _maps_and_metrics(result, cap, cap.reference)
    np.testing.assert_array_equal(got_own, own)
    if at_reference is None:
        assert got_reference is None and mode == "seed"
    else:
        np.testing.assert_array_equal(got_reference, at_reference)
        assert "crispness_reference" in got
    assert list(got) == list(expected)
    assert json.dumps(got, sort_keys=False) == json.dumps(expected, sort_keys=False)


def test_without_a_reference_there_is_no_reference_map(capture: Path) -> None:
    cap = read_capture(capture)
    result = run_capture(cap, MapperConfig())
    own, at_reference, metrics = _maps_and_metrics(result, cap, None)
    assert at_reference is None and "crispness_reference" not in metrics and len(own) > 0
