"""A viewer that connects late (or many updates behind) gets the stored map updates folded into one compacted
``mapdelta``, then the live ones: its map equals what a viewer connected from the start accumulated (the same
points up to the full map's voxel averaging, the same scans, grid parameters and path), on SQLite and PostgreSQL."""

from __future__ import annotations

import subprocess
import uuid
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from live_replay import LiveMap, replay, sse_events
from pg_cluster import PgCluster, pg_bin

from conftest import DEPTH_CONTENT_TYPE, depth_session_body, depth_upload, lidar_session_body, scan_json, sim_scans
from lidarslam.service import worker as worker_module
from lidarslam.service.api.events import COMPACT_MIN_UPDATES
from lidarslam.service.app import create_app
from lidarslam.service.live_map import MapDelta, MapSnapshot, unb64
from lidarslam.service.settings import Settings
from lidarslam.service.worker import Worker


@pytest.fixture(scope="module")
def cluster() -> Iterator[PgCluster | None]:
    pg = None
    if pg_bin() is not None:
        try:
            pg = PgCluster()
        except (RuntimeError, subprocess.SubprocessError):
            pg = None
    yield pg
    if pg is not None:
        pg.destroy()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_settings(request: Any, tmp_path: Any, cluster: PgCluster | None) -> Settings:
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'service.db'}"
    elif cluster is None:
        pytest.skip("no PostgreSQL cluster (apt-get install postgresql)")
    else:
        url = cluster.create_database("c" + uuid.uuid4().hex[:10])
    return Settings(db_url=url, admin_token="admin-secret", checkpoint_every=5)


@pytest.fixture(autouse=True)
def one_update_per_frame(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every frame commits alone, as in a live 10 Hz session (a backlog would be grouped)."""
    monkeypatch.setattr(worker_module, "GROUP_S", 0.0)


class Viewer:
    """A viewer's cursors and map: catch-up requests (``follow=false``) resume where the last one stopped."""

    def __init__(self, client: TestClient, sid: str, h: dict[str, str]) -> None:
        self.client, self.sid, self.h = client, sid, h
        self.after = self.map_after = -1
        self.live, self.poses, self.events = LiveMap(), [], 0
        self.bodies: list[dict[str, Any]] = []

    def catch_up(self) -> None:
        url = f"/api/v1/sessions/{self.sid}/events?after={self.after}&map_after={self.map_after}&follow=false"
        res = self.client.get(url, headers=self.h)
        assert res.status_code == 200
        for name, msg in sse_events(res.text):
            if name == "mapdelta":
                self.live.apply(msg)
                self.bodies.append(msg)
                self.map_after = msg["seq"]
            elif name == "pose":
                self.poses.append(msg)
                self.after = msg["seq"]

    def path(self) -> np.ndarray:
        """The drawn path as viewer.js builds it: each frame's corrected position, else its own pose's."""
        out = [self.live.corrected.get(p["seq"], np.asarray(p["pose"])[[3, 7, 11]]) for p in self.poses if p["pose"]]
        return np.asarray(out, dtype=np.float64).reshape(-1, 3)


def voxel_means(points: np.ndarray, voxel_m: float) -> dict[tuple[int, int, int], np.ndarray]:
    """Mean of the points of each voxel (edge ``voxel_m``), by voxel index."""
    keys = np.floor(points.astype(np.float64) / voxel_m).astype(np.int64)
    out: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for key, p in zip(map(tuple, keys), points.astype(np.float64), strict=True):
        out.setdefault(key, []).append(p)
    return {k: np.mean(v, axis=0) for k, v in out.items()}


def assert_same_map(late: Viewer, early: Viewer, voxel_m: float) -> None:
    """The late viewer's points are the early viewer's averaged per voxel; scans, grid and path are the same."""
    want = voxel_means(early.live.cloud(), voxel_m)
    got = late.live.cloud()
    assert len(got) == len(want) > 0
    got_keys = np.floor(got.astype(np.float64) / voxel_m).astype(np.int64)
    for key, p in zip(map(tuple, got_keys), got.astype(np.float64), strict=True):
        assert np.allclose(p, want[key], atol=1e-5)
    assert len(late.live.scans) == len(early.live.scans)
    for (o1, e1), (o2, e2) in zip(late.live.scans, early.live.scans, strict=True):
        assert np.array_equal(o1, o2) and np.array_equal(e1, e2)
    assert late.live.grid == early.live.grid
    assert [p["seq"] for p in late.poses] == [p["seq"] for p in early.poses]
    assert np.allclose(late.path(), early.path(), atol=1e-5)
    assert late.live.seqs_covered[-1][1] == early.live.seqs_covered[-1][1]


def test_a_late_2d_viewer_gets_one_snapshot_equal_to_an_early_viewers_map(db_settings: Settings) -> None:
    sensor, scans = sim_scans(3 * COMPACT_MIN_UPDATES, seed=3)
    client = TestClient(create_app(db_settings))
    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    sid, h = created["id"], {"Authorization": f"Bearer {created['token']}"}
    worker, early = Worker(client.app.state.db, db_settings), Viewer(client, created["id"], h)
    split = 2 * COMPACT_MIN_UPDATES
    for i, scan in enumerate(scans[:split]):
        assert client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(i, scan), headers=h).is_success
        worker.run(until_idle=True)
        if i % 8 == 7:
            early.catch_up()  # never far behind: every update on its own
    assert early.live.fulls == 0 and len(early.bodies) == split
    assert all("compacted" not in b for b in early.bodies)
    # A viewer joining now: one full snapshot with the id of the newest update it covers.
    late = Viewer(client, sid, h)
    late.catch_up()
    assert len(late.bodies) == 1 and late.live.fulls == 1
    snap = late.bodies[0]
    assert snap["compacted"] == split and (snap["first_seq"], snap["seq"]) == (0, split - 1)
    voxel = snap["voxel_m"]
    assert voxel > 0 and len(late.live.cloud()) < len(early.live.cloud())
    assert_same_map(late, early, voxel)
    # Then the live ones: both viewers follow the next frames update by update, and still agree.
    for i, scan in enumerate(scans[split:], start=split):
        assert client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(i, scan), headers=h).is_success
        worker.run(until_idle=True)
        if i % 8 == 7:
            early.catch_up()
            late.catch_up()
    early.catch_up()
    late.catch_up()
    assert len(late.bodies) == 1 + len(scans) - split and "compacted" not in late.bodies[-1]
    # The live updates are appended as they came: after the snapshot's points, the early viewer's since then.
    n_early_at_split = sum(b["count"] for b in early.bodies[:split])
    assert np.array_equal(late.live.cloud()[snap["count"] :], early.live.cloud()[n_early_at_split:])
    assert len(late.live.scans) == len(early.live.scans)
    assert [p["seq"] for p in late.poses] == list(range(len(scans)))
    assert np.allclose(late.path(), early.path(), atol=1e-5)


def test_a_viewer_far_behind_gets_one_delta_and_a_late_depth_viewer_one_snapshot(settings: Settings) -> None:
    from lidarslam.sim.depth_camera import synthetic_frames

    n = COMPACT_MIN_UPDATES + 8
    frames = synthetic_frames(n, shape=(48, 64), rate_hz=10.0)
    client = TestClient(create_app(settings))
    created = client.post("/api/v1/sessions", json=depth_session_body(frames[0])).json()
    sid, h = created["id"], {"Authorization": f"Bearer {created['token']}"}
    worker = Worker(client.app.state.db, settings)
    early, behind = Viewer(client, sid, h), Viewer(client, sid, h)
    for i, f in enumerate(frames):
        body = depth_upload(i, f, confidence=False).encode()
        res = client.post(f"/api/v1/sessions/{sid}/frames", content=body,
                          headers={**h, "Content-Type": DEPTH_CONTENT_TYPE})  # fmt: skip
        assert res.status_code == 200, res.text
        worker.run(until_idle=True)
        early.catch_up()
        if i == 3:
            behind.catch_up()
    assert len(early.bodies) == n and early.live.fulls == 0
    # Far behind (it holds frames 0..3): the rest as one delta, its points the early viewer's since then, thinned.
    behind.catch_up()
    assert len(behind.bodies) == 5 and behind.live.fulls == 0
    merged = behind.bodies[-1]
    assert not merged["full"] and merged["compacted"] == n - 4 and (merged["first_seq"], merged["seq"]) == (4, n - 1)
    head = sum(b["count"] for b in early.bodies[:4])
    assert np.array_equal(behind.live.cloud()[:head], early.live.cloud()[:head])
    want = voxel_means(early.live.cloud()[head:], merged["voxel_m"])
    assert merged["count"] == len(want) > 0
    assert np.allclose(merged["pose"], early.bodies[-1]["pose"])
    # Late: one full snapshot equal to the early viewer's map.
    late = Viewer(client, sid, h)
    late.catch_up()
    assert len(late.bodies) == 1 and late.bodies[0]["full"] and late.bodies[0]["compacted"] == n
    assert "scans" not in late.bodies[0]
    assert_same_map(late, early, late.bodies[0]["voxel_m"])
    # Resuming with the snapshot's id continues exactly after it (nothing twice, nothing missed).
    res = client.get(f"/api/v1/sessions/{sid}/events?after={n - 1}&map_after={n - 1}&follow=false", headers=h)
    assert replay(res.text)[0].seqs_covered == [] and replay(res.text)[1] == []


def _body(first: int, seq: int, pts: np.ndarray, *, full: bool = False, path: list[int] | None = None) -> bytes:
    d = MapDelta(first, seq, full=full, points=pts.astype(np.float32), pose=[float(seq)] * 16, voxel_m=1.0)
    if path is not None:
        d.path_seqs, d.path_xyz = path, np.array([[s, -s, 0.5] for s in path], np.float32)
    return d.to_json()


def test_a_full_update_among_the_folded_ones_drops_what_came_before_it() -> None:
    rng = np.random.default_rng(0)
    a, b, c = rng.uniform(0, 4, (50, 3)), rng.uniform(0, 4, (40, 3)), rng.uniform(0, 4, (30, 3))
    snap = MapSnapshot(full=False)
    for payload in (_body(4, 4, a), _body(5, 6, b, full=True, path=[0, 1, 2, 3, 5, 6]), _body(7, 7, c)):
        snap.add(payload)
    poses = [(s, [0.0, 0, 0, 10.0 + s, 0, 0, 0, 20.0, 0, 0, 0, 30.0, 0, 0, 0, 1]) for s in (0, 4, 5, 6, 7)]
    out = __import__("json").loads(snap.to_json(poses))
    assert out["full"] and (out["first_seq"], out["seq"], out["compacted"]) == (5, 7, 3)
    want = voxel_means(np.vstack([b, c]).astype(np.float32), 1.0)
    got = unb64(out["points"], 3)
    assert len(got) == len(want)
    for p in got:
        assert np.allclose(p, want[tuple(np.floor(p.astype(np.float64)).astype(np.int64))], atol=1e-5)
    # The path: the full update's corrected positions, then the own poses of the frames it did not correct.
    assert out["path_seqs"] == [0, 1, 2, 3, 4, 5, 6, 7]
    xyz = unb64(out["path"], 3)
    assert np.allclose(xyz[[0, 1, 2, 3, 5, 6]], [[s, -s, 0.5] for s in (0, 1, 2, 3, 5, 6)])
    assert np.allclose(xyz[[4, 7]], [[14.0, 20.0, 30.0], [17.0, 20.0, 30.0]])
    assert out["pose"] == [7.0] * 16
