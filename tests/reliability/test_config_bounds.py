"""Session ``config`` overrides (issue 14, item 3): unbounded ones hung the worker (``icp_iterations`` 2e8 with
``icp_tolerance`` 0) or made one ``GET map.pgm`` take 30 s and 3 GB (``grid.resolution_m`` 0.005); a depth session
could take no overrides at all (``MapperConfig.from_dict`` does not exist).

Session creation against a real server on loopback; the grid's cell count through the session pipeline itself.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from reliability_helpers import lidar_session_body, sim_scans, start_server

from lidarslam.service.codec import SCAN_ENCODING, ScanUpload, UploadError
from lidarslam.service.depth_pipeline import DepthPipeline
from lidarslam.service.pipelines import validate_params
from lidarslam.service.scan_pipeline import ScanPipeline

INTR = {"fx": 200.0, "fy": 200.0, "cx": 128.0, "cy": 96.0}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    tmp = tmp_path_factory.mktemp("bounds")
    srv = start_server(f"sqlite:///{tmp / 'bounds.db'}", tmp)
    try:
        yield srv
    finally:
        srv.stop()


LIDAR_REFUSED = [
    ({"frontend": {"icp_iterations": 200_000_000, "icp_tolerance": 0}}, "config.frontend.icp_iterations"),
    ({"grid": {"resolution_m": 0.005}}, "config.grid.resolution_m"),
    ({"frontend": {"icp_iterations": 10**400}}, "config.frontend.icp_iterations"),
    ({"frontend": {"max_range_m": 10**400}}, "config.frontend.max_range_m"),
    ({"loop_closure": {"angular_step_rad": 1e-9}}, "config.loop_closure.angular_step_rad"),
    ({"refine": {"iterations": 1000}}, "config.refine.iterations"),
    ({"keyframes": {"max_interval_s": 1e300}}, "config.keyframes.max_interval_s"),
    ({"frontend": {"local_map_keyframes": 1.5}}, "config.frontend.local_map_keyframes"),
    ({"frontend": {"nope": 1}}, "config.frontend.nope"),
    ({"grid": 3}, "config.grid"),
]
DEPTH_REFUSED = [
    ({"registration": {"max_iterations": 100_000}}, "config.registration.max_iterations"),
    ({"map": {"voxel_m": 0.0001}}, "config.map.voxel_m"),
    ({"keyframes": {"local_map_size": 10**400}}, "config.keyframes.local_map_size"),
    ({"preprocess": {"stride": -1}}, "config.preprocess.stride"),
]


def test_unbounded_config_overrides_are_refused_naming_the_field(server: Any) -> None:
    sensor, _ = sim_scans(1)
    with httpx.Client(base_url=server.url, timeout=30) as http:
        for config, field in LIDAR_REFUSED:
            res = http.post("/api/v1/sessions", json={**lidar_session_body(sensor), "config": config})
            assert res.status_code == 422, (config, res.status_code, res.text[:300])
            assert res.json()["field"] == field, (config, res.json())
        for config, field in DEPTH_REFUSED:
            res = http.post("/api/v1/sessions", json={"kind": "depth", "intrinsics": INTR, "config": config})
            assert res.status_code == 422, (config, res.status_code, res.text[:300])
            assert res.json()["field"] == field, (config, res.json())
        # within the bounds: accepted, for both kinds
        ok = http.post("/api/v1/sessions", json={**lidar_session_body(sensor),
                                                 "config": {"frontend": {"icp_iterations": 50}}})  # fmt: skip
        assert ok.status_code == 201, ok.text[:300]


def test_a_depth_session_takes_config_overrides(server: Any) -> None:
    config = {"keyframes": {"local_map_size": 20}, "map": {"voxel_m": 0.03}}
    with httpx.Client(base_url=server.url, timeout=30) as http:
        res = http.post("/api/v1/sessions", json={"kind": "depth", "intrinsics": INTR, "config": config})
    assert res.status_code == 201, res.text[:300]
    pipeline = DepthPipeline({"intrinsics": list(INTR.values()), "config": config})
    assert pipeline.core.config.keyframes.local_map_size == 20 and pipeline.core.config.map.voxel_m == 0.03


def test_the_occupancy_grid_cell_count_is_bounded() -> None:
    """Three 29 m scans at the finest resolution allowed (1 cm) and the longest grid range: refused before the
    grid is allocated (was: 30 s and +3 GB at 5 mm in the API process, the 144 MB result cached)."""
    sensor, scans = sim_scans(3)
    body = {**lidar_session_body(sensor), "range_max": 40.0}
    params = validate_params("lidar2d", {k: v for k, v in body.items() if k not in ("kind", "name")}
                             | {"config": {"grid": {"resolution_m": 0.01, "max_range_m": 100.0}}},
                             max_beams=100_000, max_pixels=4_000_000)  # fmt: skip
    pipeline = ScanPipeline(params)
    angles = np.asarray(sensor.angles)
    for i, scan in enumerate(scans):
        ranges = np.full(angles.size, 29.0, dtype=np.float32)
        odom = tuple(scan.odom.as_vector()) if scan.odom is not None else None
        pipeline.add(SCAN_ENCODING, ScanUpload(i, float(scan.stamp), ranges, None, odom).encode())  # type: ignore[arg-type]
    t0 = time.monotonic()
    with pytest.raises(UploadError) as err:
        pipeline.occupancy_grid()
    assert err.value.status == 413 and err.value.field == "config.grid.resolution_m", err.value
    assert time.monotonic() - t0 < 1.0
    # the default resolution on the same scans renders
    default = ScanPipeline({k: v for k, v in params.items() if k != "config"})
    for i, scan in enumerate(scans):
        default.add(SCAN_ENCODING, ScanUpload(i, float(scan.stamp), np.full(angles.size, 29.0, np.float32), None,
                                              None).encode())  # fmt: skip
    assert default.occupancy_grid().shape[0] > 100


def test_delete_stops_the_work_of_a_costly_session(server: Any) -> None:
    """The costliest config within the bounds, 40 scans stored: a DELETE stops the worker within about one frame
    (before: a session with icp_iterations 2e8 was never stopped, by DELETE or by its lease)."""
    import threading

    from reliability_helpers import binary_headers, scan_binary

    from lidarslam.service.db import Database
    from lidarslam.service.settings import Settings
    from lidarslam.service.worker import Worker

    sensor, scans = sim_scans(40)
    config = {"frontend": {"icp_iterations": 50, "local_map_keyframes": 50, "map_voxel_m": 0.02, "restarts": 2},
              "keyframes": {"distance_m": 0.0, "angle_rad": 0.0},
              "loop_closure": {"every_n_keyframes": 1, "min_keyframe_gap": 10, "max_candidates": 4,
                               "base_radius_m": 20.0, "max_radius_m": 20.0, "base_window_rad": 1.0,
                               "max_window_rad": 1.0, "resolution_m": 0.05}}  # fmt: skip
    with httpx.Client(base_url=server.url, timeout=30) as http:
        s = http.post("/api/v1/sessions", json={**lidar_session_body(sensor), "config": config}).json()
        for i, scan in enumerate(scans):
            res = http.post(f"/api/v1/sessions/{s['id']}/frames", content=scan_binary(i, scan),
                            headers=binary_headers(s["token"]))  # fmt: skip
            assert res.status_code == 200, res.text[:200]
        db_url = server.proc.args[server.proc.args.index("--db") + 1]
        db = Database(db_url, durable=False)
        worker = Worker(db, Settings(db_url=db_url, lease_s=30.0))
        thread = threading.Thread(target=worker.run, kwargs={"until_idle": True}, daemon=True)
        thread.start()
        try:
            deadline = time.monotonic() + 60
            while worker.stats.frames < 12 and thread.is_alive():
                assert time.monotonic() < deadline, worker.stats
                time.sleep(0.05)
            assert http.delete(f"/api/v1/sessions/{s['id']}", headers={"Authorization": f"Bearer {s['token']}"}
                               ).status_code == 200  # fmt: skip
            t0 = time.monotonic()
            thread.join(timeout=30)
            stopped_s = time.monotonic() - t0
        finally:
            db.dispose()
    assert not thread.is_alive() and stopped_s < 6.0, (stopped_s, worker.stats)
    assert worker.stats.frames < len(scans), worker.stats


@pytest.mark.parametrize("kind", ["lidar2d", "depth"])
def test_a_whole_saved_config_is_within_the_bounds(kind: str) -> None:
    """Every default value passes (a config.json saved beside a run may be sent back whole)."""
    from dataclasses import asdict

    from lidarslam.service.config_bounds import check_config, default_config

    config = asdict(default_config(kind))
    assert check_config(kind, config) == config
