"""The session kinds' registry: one pipeline class per kind, the same contract, and checkpoints written by the
one-class pipeline of before (``SessionPipeline``, one ``LiveMapTracker`` for both kinds) still unpickling as
their kind's classes and going on alike."""

from __future__ import annotations

import pickle
from typing import Any

import numpy as np
import pytest

from conftest import lidar_session_body, sim_scans
from lidarslam.service.codec import SCAN_ENCODING, ScanUpload, UploadError
from lidarslam.service.depth_pipeline import DepthPipeline
from lidarslam.service.live_map import LiveMapTracker, ScanLiveMap
from lidarslam.service.pipeline_base import GridPipeline, MeshPipeline
from lidarslam.service.pipelines import KINDS, PIPELINES, SessionPipeline, new_pipeline
from lidarslam.service.render import render
from lidarslam.service.scan_pipeline import ScanPipeline


def test_every_kind_has_its_class() -> None:
    assert KINDS == ("lidar2d", "depth")
    assert {"lidar2d": ScanPipeline, "depth": DepthPipeline} == PIPELINES
    for kind in KINDS:
        assert kind == type(new_pipeline(kind, {})).KIND
    with pytest.raises(UploadError, match="cannot build the nope pipeline: unknown session kind 'nope'"):
        new_pipeline("nope", {})


def test_the_artefacts_a_kind_lacks_are_404() -> None:
    scan, depth = new_pipeline("lidar2d", {}), new_pipeline("depth", {})
    assert isinstance(scan, GridPipeline) and not isinstance(scan, MeshPipeline)
    assert isinstance(depth, MeshPipeline) and not isinstance(depth, GridPipeline)
    with pytest.raises(UploadError, match="meshes exist for depth sessions only") as err:
        render(scan, "mesh.ply")
    assert err.value.status == 404
    with pytest.raises(UploadError, match="occupancy grids exist for lidar2d sessions only") as err:
        render(depth, "map.pgm")
    assert err.value.status == 404


def _as_before(pipeline: ScanPipeline) -> bytes:
    """The checkpoint the one-class pipeline would have written of ``pipeline``'s state."""
    old_live = object.__new__(LiveMapTracker)
    old_live.__dict__.update({**pipeline.live.__getstate__(), "kind": pipeline.kind})
    old = object.__new__(SessionPipeline)
    old.__dict__.update({k: v for k, v in pipeline.__dict__.items() if k != "live"}, live=old_live)
    return pickle.dumps(old, protocol=pickle.HIGHEST_PROTOCOL)


def test_a_checkpoint_of_the_one_class_pipeline_goes_on_alike() -> None:
    sensor, scans = sim_scans(12, seed=3)
    params = {k: v for k, v in lidar_session_body(sensor).items() if k in ("angles", "range_min", "range_max")}

    def body(i: int, scan: Any) -> bytes:
        return ScanUpload(i, scan.stamp, scan.ranges.astype(np.float32), None, tuple(scan.odom.as_vector())).encode()

    straight = ScanPipeline(params)
    for i, scan in enumerate(scans[:6]):
        straight.add(SCAN_ENCODING, body(i, scan), seq=i)
    straight.take_map_delta()
    resumed = pickle.loads(_as_before(straight))
    assert type(resumed) is ScanPipeline and type(resumed.live) is ScanLiveMap
    for i, scan in enumerate(scans[6:], start=6):
        _, want = straight.add(SCAN_ENCODING, body(i, scan), seq=i)
        _, got = resumed.add(SCAN_ENCODING, body(i, scan), seq=i)
        assert np.array_equal(got, want)
        a, b = straight.take_map_delta(), resumed.take_map_delta()
        assert a is not None and b is not None and a.to_json() == b.to_json()
    np.testing.assert_array_equal(resumed.map_points(), straight.map_points())
