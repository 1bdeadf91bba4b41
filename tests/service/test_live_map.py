"""The live map: every processed frame's map delta reaches the event stream, and a client that appends them
holds what the pipeline holds (2D: keyframe points and scans, whose occupancy grid is the pipeline's; depth:
keyframe points in the world), with a full refresh after a loop closure moved the poses."""

from __future__ import annotations

import itertools
import pickle
from typing import Any

import numpy as np
from fastapi.testclient import TestClient
from live_replay import LiveMap, replay

from conftest import DEPTH_CONTENT_TYPE, depth_session_body, depth_upload, lidar_session_body, scan_json
from lidarslam.geometry.se3 import transform_points_3d
from lidarslam.service.app import create_app
from lidarslam.service.settings import Settings
from lidarslam.service.store import load_checkpoint
from lidarslam.service.worker import Worker


def upload_scans(client: TestClient, scans: list[Any], sensor: Any) -> tuple[str, dict[str, str]]:
    """A lidar2d session holding ``scans`` (compact binary uploads); (id, auth header)."""
    from lidarslam.service.codec import ScanUpload

    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    h = {"Authorization": f"Bearer {created['token']}"}
    binary = {**h, "Content-Type": "application/octet-stream"}
    for i, scan in enumerate(scans):
        body = ScanUpload(i, scan.stamp, scan.ranges.astype(np.float32), None, tuple(scan.odom.as_vector())).encode()
        assert client.post(f"/api/v1/sessions/{created['id']}/frames", content=body, headers=binary).is_success
    return created["id"], h


def final_core(client: TestClient, sid: str) -> Any:
    ck = load_checkpoint(client.app.state.db, sid)
    assert ck is not None
    return pickle.loads(ck[1]).core


def events(client: TestClient, sid: str, h: dict[str, str]) -> tuple[LiveMap, list[dict[str, Any]]]:
    res = client.get(f"/api/v1/sessions/{sid}/events?max_s=0.3", headers=h)
    assert res.status_code == 200 and res.headers["content-type"].startswith("text/event-stream")
    return replay(res.text)


def assert_covers(live: LiveMap, n: int) -> None:
    """The deltas' frame ranges are contiguous, in order, and end at the last frame."""
    ranges = live.seqs_covered
    assert ranges[-1][1] == n - 1
    assert all(b[0] == a[1] + 1 for a, b in itertools.pairwise(ranges))


def test_2d_live_map_is_the_pipelines_map_with_a_full_refresh_after_a_loop(settings: Settings) -> None:
    from lidarslam.sim import sensors, simulate_sequence, worlds
    from lidarslam.slam2d.grid import build_occupancy_grid

    # A lap of the office in 0.6 m steps: the loop closes near the end (each scan is a keyframe).
    sensor = sensors.RPLIDAR_A2
    scans = simulate_sequence(
        worlds.office(), sensor, worlds.office_path(160, step_m=0.6, max_turn_deg=12), np.random.default_rng(7)
    )
    client = TestClient(create_app(settings))
    sid, h = upload_scans(client, scans, sensor)
    Worker(client.app.state.db, settings).run(until_idle=True)
    core = final_core(client, sid)
    assert core.graph_version > 0, "the simulated lap closed no loop"
    live, poses = events(client, sid, h)
    # Older deltas are deleted when a full refresh is written: a new client starts from the newest full map.
    assert live.fulls == 1 and live.seqs_covered[0][0] <= live.seqs_covered[0][1]
    assert_covers(live, len(scans))
    assert len(poses) == len(scans)
    # The scans the client ray-casts are the pipeline's keyframe scans at their (loop-closed) poses, and the grid
    # they give is the pipeline's occupancy grid (float32 transport: a handful of boundary cells may differ).
    assert len(live.scans) == len(core.keyframes)
    for k, (origin, ends) in enumerate(live.scans):
        T, kf = core.graph.poses[k], core.keyframes[k]
        want_origin = T.apply(kf.laser_origin[None, :])[0]
        want = T.apply(kf.full_points)
        want = want[np.hypot(*(want - want_origin).T) <= core.config.grid.max_range_m]
        assert np.array_equal(origin, want_origin.astype(np.float32))
        assert np.array_equal(ends, want.astype(np.float32))
    some = range(0, len(core.keyframes), 8)  # a subset keeps it quick: the full grid takes seconds to ray-cast
    got_grid = build_occupancy_grid([live.scans[k][0].astype(float) for k in some],
                                    [live.scans[k][1].astype(float) for k in some], core.config.grid)  # fmt: skip
    poses, kfs = core.graph.poses, core.keyframes
    want_grid = build_occupancy_grid([poses[k].apply(kfs[k].laser_origin[None, :])[0] for k in some],
                                     [poses[k].apply(kfs[k].full_points) for k in some], core.config.grid)  # fmt: skip
    assert got_grid.shape == want_grid.shape and got_grid.observed().mean() > 0.2
    assert np.mean(got_grid.log_odds != want_grid.log_odds) < 0.002
    assert live.grid is not None and live.grid["resolution_m"] == core.config.grid.resolution_m
    # The points: the newest full map (the pipeline's point map then) plus the keyframes added after it.
    full_seq = live.seqs_covered[0][1]
    n_full = len(live.points[0])
    later = [k for k, kf in enumerate(core.keyframes) if kf.scan_index > full_seq]
    tail = [core.graph.poses[k].apply(core.keyframes[k].points) for k in later]
    got = live.cloud()[n_full:, :2]
    want_tail = np.vstack(tail).astype(np.float32) if tail else np.zeros((0, 2), np.float32)
    assert np.array_equal(got, want_tail)
    # The corrected path is the loop-closed trajectory at the time of the full refresh (nothing moved it since).
    final = core.poses()
    assert len(live.corrected) == full_seq + 1
    for seq, xyz in live.corrected.items():
        assert np.allclose(xyz[:2], (final[seq].x, final[seq].y), atol=1e-5)


def test_depth_live_map_appends_each_keyframes_world_points(settings: Settings) -> None:
    from lidarslam.sim.depth_camera import synthetic_frames

    frames = synthetic_frames(12, shape=(48, 64), rate_hz=10.0)
    client = TestClient(create_app(settings))
    created = client.post("/api/v1/sessions", json=depth_session_body(frames[0])).json()
    sid, h = created["id"], {"Authorization": f"Bearer {created['token']}"}
    for i, f in enumerate(frames):
        body = depth_upload(i, f, confidence=False).encode()
        res = client.post(f"/api/v1/sessions/{sid}/frames", content=body,
                          headers={**h, "Content-Type": DEPTH_CONTENT_TYPE})  # fmt: skip
        assert res.status_code == 200, res.text
    Worker(client.app.state.db, settings).run(until_idle=True)
    core = final_core(client, sid)
    live, poses = events(client, sid, h)
    assert_covers(live, len(frames))
    assert len(poses) == len(frames)
    assert core.loops == 0 and live.fulls == 0 and len(core.keyframes) >= 2
    want = np.vstack([transform_points_3d(kf.T_world_camera, kf.map_points) for kf in core.keyframes])
    assert np.array_equal(live.cloud(), want.astype(np.float32))
    # Every delta carries its newest frame's pose: the last one is the last frame's.
    last_pose = np.asarray(poses[-1]["pose"]).reshape(4, 4)
    assert np.allclose(last_pose, core.trajectory().poses[-1], atol=1e-9)


def test_a_client_joining_late_gets_the_map_from_the_start(settings: Settings) -> None:
    from conftest import sim_scans

    sensor, scans = sim_scans(20, seed=2)
    client = TestClient(create_app(settings))
    sid, h = upload_scans(client, scans[:8], sensor)
    worker = Worker(client.app.state.db, settings)
    worker.run(until_idle=True)
    first, _ = events(client, sid, h)
    for i, scan in enumerate(scans[8:], start=8):
        client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(i, scan), headers=h)
    worker.run(until_idle=True)
    # after=N resumes both the poses and the map deltas after frame N; from the start, everything.
    tail = client.get(f"/api/v1/sessions/{sid}/events?max_s=0.3&after={first.seqs_covered[-1][1]}", headers=h)
    later, later_poses = replay(tail.text)
    whole, _ = events(client, sid, h)
    assert later.seqs_covered[0][0] == first.seqs_covered[-1][1] + 1 and later_poses[0]["seq"] == 8
    assert np.array_equal(np.vstack([first.cloud(), later.cloud()]), whole.cloud())
    assert len(whole.cloud()) > len(first.cloud()) > 0
    # Deleting the session deletes its map updates too.
    assert client.delete(f"/api/v1/sessions/{sid}", headers=h).status_code == 200
    from sqlalchemy import func, select

    from lidarslam.service.models import MapUpdateRow

    with client.app.state.db.read() as s:
        assert s.scalar(select(func.count()).select_from(MapUpdateRow).where(MapUpdateRow.session_id == sid)) == 0


def test_a_failing_live_map_never_costs_a_frame_its_pose(monkeypatch: Any) -> None:
    from conftest import sim_scans
    from lidarslam.service.codec import SCAN_ENCODING, ScanUpload
    from lidarslam.service.live_map import ScanLiveMap
    from lidarslam.service.scan_pipeline import ScanPipeline

    sensor, scans = sim_scans(8, seed=5)
    params = {k: v for k, v in lidar_session_body(sensor).items() if k in ("angles", "range_min", "range_max")}
    good, flaky = ScanPipeline(params), ScanPipeline(params)
    real = ScanLiveMap._after_scan

    def broken(self: ScanLiveMap, core: Any) -> None:
        if len(core.scan_stamps) == 3:
            raise RuntimeError("a bug in the live map")
        real(self, core)

    monkeypatch.setattr(ScanLiveMap, "_after_scan", broken)
    deltas = []
    for i, scan in enumerate(scans):
        body = ScanUpload(i, scan.stamp, scan.ranges.astype(np.float32), None, tuple(scan.odom.as_vector())).encode()
        _, want = good.add(SCAN_ENCODING, body, seq=i)
        _, got = flaky.add(SCAN_ENCODING, body, seq=i)
        assert np.array_equal(got, want)  # the pose never depends on the live map
        deltas.append(flaky.take_map_delta())
    assert [d.full for d in deltas if d is not None] == [False, False, True, False, False, False, False, False]
    full = deltas[2]
    assert full is not None and full.path_seqs == [0, 1, 2]
    assert len(full.scans) == sum(kf.scan_index <= 2 for kf in flaky.core.keyframes) >= 1
