"""The session kinds' registry: one pipeline class per kind, the same contract, and checkpoints written by the
one-class pipeline of before (``SessionPipeline``, one ``LiveMapTracker`` for both kinds) still unpickling as
their kind's classes and going on alike."""

from __future__ import annotations

import itertools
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


def test_a_lidar2d_session_with_beam_timing_maps_as_the_offline_slam() -> None:
    """``time_increment`` among the session's parameters: the scans are de-skewed as ``lidarslam slam2d`` does."""
    from dataclasses import replace

    from lidarslam.service.scan_pipeline import check_scan_params
    from lidarslam.sim import sensors, simulate_scan, worlds
    from lidarslam.slam2d import Slam2D

    sensor = sensors.RPLIDAR_A2
    dt = 0.1 / sensor.beam_count
    path = worlds.office_path(16, step_m=0.1, max_turn_deg=8.0)
    twists = [a.between(b).as_vector() / 0.1 for a, b in itertools.pairwise(path)]
    rng = np.random.default_rng(1)
    scans = [simulate_scan(worlds.office(), sensor, path[i], rng, stamp=0.1 * i, twist=twists[i], time_increment=dt)
             for i in range(15)]  # fmt: skip
    scans = [replace(s, ranges=s.ranges.astype(np.float32).astype(np.float64)) for s in scans]  # as uploaded
    body = {k: v for k, v in lidar_session_body(sensor).items() if k in ("angles", "range_min", "range_max")}
    params = check_scan_params({**body, "time_increment": dt}, max_beams=10_000, max_pixels=0)
    assert params["time_increment"] == dt
    online = ScanPipeline(params)
    offline = Slam2D()
    for i, scan in enumerate(scans):
        _, pose = online.add(SCAN_ENCODING, ScanUpload(i, scan.stamp, scan.ranges.astype(np.float32), None,
                                                        None).encode(), seq=i)  # fmt: skip
        want = offline.add_scan(replace(scan, pose=None))
        assert pose is not None and np.allclose(pose[:2, 3], [want.x, want.y], atol=1e-9)
    with pytest.raises(UploadError, match="longer than a second"):
        check_scan_params({**body, "time_increment": 0.01}, max_beams=10_000, max_pixels=0)
