"""A session created in an earlier session's map (issue 18, item 5): ``"map": SID``, ``"map_mode": "localize"``.

The simulated office is mapped by a first session; a second one, driving the same office from elsewhere, is
localized in that map (found without an initial pose, then tracked, near the truth), which stays as it was; the
viewer's live map of the second session is the first one's map. The refusals name their field."""

from __future__ import annotations

import pickle
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from live_replay import replay

from conftest import lidar_session_body, scan_json
from lidarslam.geometry import SE2
from lidarslam.service.app import create_app
from lidarslam.service.settings import Settings
from lidarslam.service.store import load_checkpoint
from lidarslam.service.worker import Worker

MAPPED_SCANS = 160  # about 32 m of the office loop
START, STOP = 60, 110  # the second drive: inside the mapped part, not where the map began


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def assert_refused(res: Any, status: int, field: str | None, text: str) -> None:
    assert res.status_code == status, res.text
    body = res.json()
    assert body["status"] == status and body.get("field") == field, body
    assert text.lower() in body["error"].lower(), body["error"]


@dataclass
class Office:
    client: TestClient
    settings: Settings
    sensor: Any
    path: list[SE2]
    map_sid: str
    map_token: str
    T_world_map: SE2  # the first session's map frame in the simulated world


def upload(client: TestClient, sid: str, token: str, scans: list[Any], first: int = 0) -> None:
    for seq, scan in enumerate(scans, start=first):
        res = client.post(f"/api/v1/sessions/{sid}/frames", json=scan_json(seq, scan), headers=auth(token))
        assert res.status_code == 200, res.text


def process(office: Office) -> None:
    Worker(office.client.app.state.db, office.settings).run(until_idle=True)


@pytest.fixture(scope="module")
def office(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Office]:
    tmp: Path = tmp_path_factory.mktemp("in_map")
    yield map_office(f"sqlite:///{tmp / 'service.db'}")


def map_office(db_url: str) -> Office:
    """The first session: MAPPED_SCANS scans of the office mapped, on the database at ``db_url``."""
    from lidarslam.sim import sensors, simulate_sequence, worlds

    settings = Settings(db_url=db_url, admin_token="admin-secret", checkpoint_every=5)
    client = TestClient(create_app(settings))
    sensor = sensors.RPLIDAR_A2
    path = worlds.office_path(MAPPED_SCANS)
    scans = simulate_sequence(worlds.office(), sensor, path, np.random.default_rng(0))
    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    upload(client, created["id"], created["token"], scans)
    office = Office(client, settings, sensor, path, created["id"], created["token"], SE2.identity())
    process(office)
    first = client.get(f"/api/v1/sessions/{created['id']}/poses?limit=1", headers=auth(created["token"])).json()
    T = np.asarray(first["poses"][0]["pose"]).reshape(4, 4)  # the map frame: where the first session began
    office.T_world_map = path[0] @ SE2(T[0, 3], T[1, 3], float(np.arctan2(T[1, 0], T[0, 0]))).inverse()
    return office


def second_drive(office: Office, seed: int) -> list[Any]:
    from lidarslam.sim import simulate_sequence, worlds

    return simulate_sequence(worlds.office(), office.sensor, office.path[START:STOP], np.random.default_rng(seed))


def create_in_map(office: Office, **extra: Any) -> tuple[str, str]:
    body = {**lidar_session_body(office.sensor), "map": office.map_sid, **extra}
    res = office.client.post("/api/v1/sessions", json=body, headers=auth(office.map_token))
    assert res.status_code == 201, res.text
    return res.json()["id"], res.json()["token"]


def map_outputs(office: Office, sid: str, token: str) -> dict[str, bytes]:
    return {name: office.client.get(f"/api/v1/sessions/{sid}/{name}", headers=auth(token)).content
            for name in ("map.ply", "map.pgm", "map.yaml")}  # fmt: skip


def test_a_session_is_localized_in_an_earlier_sessions_map_which_stays_unchanged(office: Office) -> None:
    client = office.client
    before = map_outputs(office, office.map_sid, office.map_token)
    map_status = client.get(f"/api/v1/sessions/{office.map_sid}", headers=auth(office.map_token)).json()
    sid, token = create_in_map(office)  # map_mode: "localize" by default
    upload(client, sid, token, second_drive(office, seed=5))
    process(office)

    status = client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()
    assert status["frames_processed"] == STOP - START and status["errors"] == 0 and status["last_error"] is None
    assert status["map"] == {"session": office.map_sid, "seq": MAPPED_SCANS - 1, "mode": "localize"}
    loc = status["localization"]
    assert loc["status"] == "tracked" and loc["seq"] == STOP - START - 1 and loc["score"] > 0.9
    assert loc["counts"]["global"] == 1 and loc["counts"].get("lost", 0) == 0
    assert loc["counts"]["not localized"] <= 5 and sum(loc["counts"].values()) == STOP - START

    poses = client.get(f"/api/v1/sessions/{sid}/poses", headers=auth(token)).json()["poses"]
    found = [p for p in poses if p["pose"] is not None]
    assert found[0]["localization"]["status"] == "global"
    for p in poses:
        if p["pose"] is None:  # not localized yet: no pose and no error, the reason instead
            assert p["error"] is None and p["localization"]["status"] == "not localized"
            assert p["localization"]["reason"]
            continue
        T = np.asarray(p["pose"]).reshape(4, 4)
        got = office.T_world_map @ SE2(T[0, 3], T[1, 3], float(np.arctan2(T[1, 0], T[0, 0])))
        err = got.between(office.path[START + p["seq"]])
        assert err.translation_norm < 0.05 and abs(np.degrees(err.theta)) < 1.0, (p["seq"], err)
    tum = client.get(f"/api/v1/sessions/{sid}/trajectory.tum", headers=auth(token)).text.strip().splitlines()
    assert len(tum) == len(found)

    # The map session is untouched, and the new session's map downloads are the map it was localized in.
    assert map_outputs(office, office.map_sid, office.map_token) == before
    again = client.get(f"/api/v1/sessions/{office.map_sid}", headers=auth(office.map_token)).json()
    assert again["checkpoint_seq"] == map_status["checkpoint_seq"] and again["updated_at"] == map_status["updated_at"]
    assert map_outputs(office, sid, token) == before


def test_an_extending_session_pickled_before_it_is_localized_goes_on_alike(office: Office) -> None:
    """The extend core checkpointed while its scans are still held (not yet localized in the map): the
    continuation's localizer is pickled without its likelihood grid, and the copy goes on as the original."""
    from lidarslam.service.in_map import Extension2D, load_map2d_bytes

    base = load_base_map_of(office)
    original = Extension2D(load_map2d_bytes(base.payload), None)
    scans = second_drive(office, seed=11)[:8]
    assert original.add_scan(scans[0]) is None and original.detail()["status"] == "not localized"  # type: ignore[index]
    copy = pickle.loads(pickle.dumps(original))
    assert copy.continuation._localizer is not None and copy.continuation._localizer._grid is None
    for scan in scans[1:]:
        a, b = original.add_scan(scan), copy.add_scan(scan)
        assert a == b
    assert original.continuation.slam is not None
    assert np.array_equal(copy.trajectory().poses, original.trajectory().poses)


def load_base_map_of(office: Office) -> Any:
    """The map a session created now in the module's map session would get (as the API takes it)."""
    from lidarslam.service import store
    from lidarslam.service.in_map import take_base_map

    db = office.client.app.state.db
    return take_base_map(office.map_sid, "lidar2d", "extend", store.load_checkpoint(db, office.map_sid), "lidar2d")


@pytest.mark.postgres
def test_localized_in_a_map_on_postgresql(cluster: Any) -> None:
    """The same on PostgreSQL (migration 0005 there: session_maps, the poses' localization columns)."""
    office = map_office(cluster.create_database("inmap" + uuid.uuid4().hex[:8]))
    before = map_outputs(office, office.map_sid, office.map_token)
    sid, token = create_in_map(office)
    upload(office.client, sid, token, second_drive(office, seed=5)[:20])
    process(office)
    status = office.client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()
    assert status["frames_processed"] == 20 and status["localization"]["status"] == "tracked"
    assert status["localization"]["counts"]["global"] == 1
    assert map_outputs(office, office.map_sid, office.map_token) == before == map_outputs(office, sid, token)
    office.client.app.state.db.dispose()


def test_the_viewer_gets_the_old_map_under_the_new_trajectory(office: Office) -> None:
    """The event stream the viewer reads: the map's keyframe scans and points (its grid), then the localized
    poses with their status."""
    client = office.client
    sid, token = create_in_map(office, map_mode="localize")
    upload(client, sid, token, second_drive(office, seed=6)[:12])
    process(office)
    res = client.get(f"/api/v1/sessions/{sid}/events?max_s=0.3", headers=auth(token))
    live, pose_events = replay(res.text)
    core = pickle.loads(load_checkpoint(client.app.state.db, office.map_sid)[1]).core  # type: ignore[index]
    assert len(live.scans) == len(core.keyframes)
    want = np.vstack([T.apply(kf.points) for T, kf in zip(core.graph.poses, core.keyframes, strict=True)])
    assert np.array_equal(live.cloud()[:, :2], want.astype(np.float32))
    assert live.grid is not None and live.grid["resolution_m"] == core.config.grid.resolution_m
    assert len(pose_events) == 12
    assert {e["localization"]["status"] for e in pose_events} <= {"global", "tracked", "not localized"}
    assert pose_events[-1]["localization"]["status"] == "tracked" and pose_events[-1]["pose"] is not None


def test_checkpoints_leave_the_likelihood_grid_out_and_a_restart_continues_to_the_bit(office: Office) -> None:
    """A worker that dies between frames: the next one restores the checkpoint (the localizer's grid rebuilt on
    first use) and replays the frames after it; the poses are those of one uninterrupted run."""
    client, db = office.client, office.client.app.state.db
    scans = second_drive(office, seed=7)
    straight, straight_token = create_in_map(office)
    upload(client, straight, straight_token, scans)
    process(office)
    restarted, restarted_token = create_in_map(office)
    upload(client, restarted, restarted_token, scans[:23])
    Worker(db, office.settings).run(until_idle=True)
    checkpoint = load_checkpoint(db, restarted)
    assert checkpoint is not None
    localizer = pickle.loads(checkpoint[1]).core.localizer
    assert localizer._grid is None and localizer.pose is not None  # tracking state kept, the grid left out
    upload(client, restarted, restarted_token, scans[23:], first=23)
    Worker(db, office.settings).run(until_idle=True)  # a new worker: nothing cached, the checkpoint and a replay
    a = client.get(f"/api/v1/sessions/{straight}/poses", headers=auth(straight_token)).json()["poses"]
    b = client.get(f"/api/v1/sessions/{restarted}/poses", headers=auth(restarted_token)).json()["poses"]
    assert len(a) == len(b) == len(scans) and a == b


def test_refusals_name_their_field(office: Office) -> None:
    client = office.client
    body = {**lidar_session_body(office.sensor), "map": office.map_sid}
    admin = auth("admin-secret")
    other = client.post("/api/v1/sessions", json=lidar_session_body(office.sensor)).json()  # nothing mapped
    unknown = "0" * 32
    assert_refused(client.post("/api/v1/sessions", json=body), 401, "map", "map session's token")
    assert client.post("/api/v1/sessions", json=body).headers["www-authenticate"] == "Bearer"
    assert_refused(client.post("/api/v1/sessions", json=body, headers=auth(other["token"])), 403, "map",
                   f"does not grant access to the map session {office.map_sid}")  # fmt: skip
    # Unknown or not readable: the same answer, but the admin is told it does not exist.
    assert_refused(client.post("/api/v1/sessions", json={**body, "map": unknown}, headers=auth(other["token"])),
                   403, "map", "does not grant access")  # fmt: skip
    assert_refused(client.post("/api/v1/sessions", json={**body, "map": unknown}, headers=admin), 404, "map",
                   f"map session {unknown} does not exist")  # fmt: skip
    assert_refused(client.post("/api/v1/sessions", json={**body, "map": "nope"}, headers=admin), 422, "map",
                   "32 lowercase hex")  # fmt: skip
    assert_refused(client.post("/api/v1/sessions", json={**body, "map": other["id"]}, headers=auth(other["token"])),
                   409, "map", "holds no map yet")  # fmt: skip
    depth = {"kind": "depth", "width": 4, "height": 4, "intrinsics": {"fx": 2.0, "fy": 2.0, "cx": 2.0, "cy": 2.0}}
    assert_refused(client.post("/api/v1/sessions", json={**depth, "map": office.map_sid}, headers=admin), 422,
                   "map", "is a lidar2d session")  # fmt: skip
    no_map = {**lidar_session_body(office.sensor), "map_mode": "localize"}
    assert_refused(client.post("/api/v1/sessions", json=no_map), 422, "map_mode", "map_mode needs map")
    config = {**body, "config": {"frontend": {"max_range_m": 20.0}}}
    assert_refused(client.post("/api/v1/sessions", json=config, headers=admin), 422, "config", "map's config")
    assert_refused(client.post("/api/v1/sessions", json={**body, "map_mode": "both"}, headers=admin), 422, None,
                   "map_mode")  # fmt: skip


def test_an_extending_session_maps_on_into_one_map_and_leaves_the_map_session_as_it_was(office: Office) -> None:
    """``map_mode: extend``: a drive that starts in the mapped part and goes on beyond it; localized in the map
    first (no pose until then), then mapped on: one map of the old keyframes and the new, near the truth."""
    from lidarslam.sim import simulate_sequence, worlds

    client = office.client
    before = map_outputs(office, office.map_sid, office.map_token)
    path = worlds.office_path(MAPPED_SCANS + 80)
    drive = simulate_sequence(worlds.office(), office.sensor, path[100:], np.random.default_rng(5))
    sid, token = create_in_map(office, map_mode="extend", config={"loop_closure": {"enabled": True}})
    upload(client, sid, token, drive)
    process(office)

    status = client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()
    assert status["frames_processed"] == len(drive) and status["errors"] == 0
    assert status["map"] == {"session": office.map_sid, "seq": MAPPED_SCANS - 1, "mode": "extend"}
    counts = status["localization"]["counts"]
    assert counts["global"] == 1 and counts["not localized"] <= 5
    poses = client.get(f"/api/v1/sessions/{sid}/poses?limit=1000", headers=auth(token)).json()["poses"]
    held = counts["not localized"]
    assert all(p["pose"] is None for p in poses[:held]) and all(p["pose"] is not None for p in poses[held:])
    for p in poses[held:]:
        T = np.asarray(p["pose"]).reshape(4, 4)
        got = office.T_world_map @ SE2(T[0, 3], T[1, 3], float(np.arctan2(T[1, 0], T[0, 0])))
        err = got.between(path[100 + p["seq"]])
        assert err.translation_norm < 0.1 and abs(np.degrees(err.theta)) < 2.0, (p["seq"], err)
    # One map: the old keyframes first, at their poses, then this session's, beyond the old map's reach.
    core = pickle.loads(load_checkpoint(client.app.state.db, sid)[1]).core  # type: ignore[index]
    old = pickle.loads(load_checkpoint(client.app.state.db, office.map_sid)[1]).core  # type: ignore[index]
    slam = core.continuation.slam
    assert slam.map_keyframes == len(old.keyframes) and len(slam.keyframes) > len(old.keyframes) + 20
    assert core.continuation._localizer is None  # started: no localizer (nor its grid) left in the checkpoint
    # The viewer: the whole map again once the run started (old and new keyframes), then what it gained.
    live, _ = replay(client.get(f"/api/v1/sessions/{sid}/events?max_s=0.3", headers=auth(token)).text)
    assert live.fulls == 1 and len(live.scans) == len(slam.keyframes)
    grown = map_outputs(office, sid, token)
    assert len(grown["map.ply"]) > 1.3 * len(before["map.ply"])
    assert map_outputs(office, office.map_sid, office.map_token) == before


def test_the_session_keeps_its_map_when_the_map_session_is_deleted(office: Office) -> None:
    """(Last: it deletes the module's map session.) A session in a map holds its own copy: rebuilt from nothing
    after the map session is gone, it localizes as before."""
    client, db = office.client, office.client.app.state.db
    scans = second_drive(office, seed=8)[:15]
    sid, token = create_in_map(office)
    upload(client, sid, token, scans)
    process(office)
    before = client.get(f"/api/v1/sessions/{sid}/poses", headers=auth(token)).json()["poses"]
    assert client.delete(f"/api/v1/sessions/{office.map_sid}", headers=auth(office.map_token)).status_code == 200
    with db.session() as s:  # no checkpoint: the next worker builds the pipeline from the session's map copy
        from lidarslam.service.models import CheckpointRow, MapUpdateRow, PoseRow, SessionRow

        for table in (CheckpointRow, MapUpdateRow, PoseRow):
            s.query(table).filter(table.session_id == sid).delete()
        s.query(SessionRow).filter(SessionRow.id == sid).update({"next_seq": 0})
    process(office)
    assert client.get(f"/api/v1/sessions/{sid}/poses", headers=auth(token)).json()["poses"] == before


def upload_depth(client: TestClient, sid: str, token: str, frames: list[Any]) -> None:
    from conftest import DEPTH_CONTENT_TYPE, depth_upload

    for seq, frame in enumerate(frames):
        res = client.post(f"/api/v1/sessions/{sid}/frames", content=depth_upload(seq, frame).encode(),
                          headers={**auth(token), "Content-Type": DEPTH_CONTENT_TYPE})  # fmt: skip
        assert res.status_code == 200, res.text


def map_depth_room(client: TestClient, settings: Settings) -> tuple[list[Any], dict[str, Any], np.ndarray]:
    """A depth session mapping the simulated room, processed: its frames, its created body (id, token) and
    T_world_map, the map's frame in the simulation's (from its first pose)."""
    from conftest import depth_session_body
    from lidarslam.geometry.se3 import se3_inverse
    from lidarslam.sim.depth_camera import synthetic_frames

    mapping = synthetic_frames(30, shape=(96, 128), noise_m=0.003)
    created = client.post("/api/v1/sessions", json=depth_session_body(mapping[0])).json()
    upload_depth(client, created["id"], created["token"], mapping)
    Worker(client.app.state.db, settings).run(until_idle=True)
    first = client.get(f"/api/v1/sessions/{created['id']}/poses?limit=1", headers=auth(created["token"])).json()
    T_world_map = mapping[0].T_world_camera @ se3_inverse(np.asarray(first["poses"][0]["pose"]).reshape(4, 4))
    return mapping, created, T_world_map


def test_a_depth_session_is_relocalized_in_an_earlier_depth_sessions_map(settings: Settings) -> None:
    """Depth frames of the simulated room, no pose given: found by the global step, then tracked, within the
    map's own error of the truth; the map downloads are the map session's, the map is left out of checkpoints."""
    from conftest import depth_session_body, depth_upload
    from lidarslam.geometry.se3 import se3_inverse
    from lidarslam.sim.depth_camera import synthetic_frames

    client = TestClient(create_app(settings))
    db = client.app.state.db
    mapping, created, T_world_map = map_depth_room(client, settings)

    body = {**depth_session_body(mapping[0]), "map": created["id"]}
    res = client.post("/api/v1/sessions", json=body, headers=auth(created["token"]))
    assert res.status_code == 201, res.text
    sid, token = res.json()["id"], res.json()["token"]
    drive = synthetic_frames(30, shape=(96, 128), noise_m=0.003, seed=4)[14:20]
    upload_depth(client, sid, token, drive)
    Worker(db, settings).run(until_idle=True)

    poses = client.get(f"/api/v1/sessions/{sid}/poses", headers=auth(token)).json()["poses"]
    assert [p["localization"]["status"] for p in poses] == ["global"] + ["tracked"] * (len(drive) - 1)
    for p, frame in zip(poses, drive, strict=True):
        d = se3_inverse(frame.T_world_camera) @ T_world_map @ np.asarray(p["pose"]).reshape(4, 4)
        angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
        assert np.linalg.norm(d[:3, 3]) < 0.04 and angle < 2.0, (p["seq"], d)
    status = client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()
    assert status["map"]["mode"] == "localize" and status["localization"]["counts"] == {"global": 1, "tracked": 5}
    map_ply = client.get(f"/api/v1/sessions/{created['id']}/map.ply", headers=auth(created["token"])).content
    assert client.get(f"/api/v1/sessions/{sid}/map.ply", headers=auth(token)).content == map_ply
    mesh = client.get(f"/api/v1/sessions/{sid}/mesh.ply", headers=auth(token))
    assert mesh.status_code == 404 and "fuses no mesh" in mesh.json()["error"]
    checkpoint = load_checkpoint(db, sid)
    assert checkpoint is not None and pickle.loads(checkpoint[1]).core.relocalizer.map is None
    # Restored from it (a worker killed after frame 5), the map is rebuilt and tracking goes on from the last pose.
    from lidarslam.service.codec import DEPTH_ENCODING

    restored = pickle.loads(checkpoint[1])
    restored.prepare()  # as the worker does after a restore: the map built outside any frame's time budget
    assert restored.core.relocalizer.map is not None
    following = synthetic_frames(30, shape=(96, 128), noise_m=0.003, seed=4)[20]
    _stamp, T = restored.add(DEPTH_ENCODING, depth_upload(len(drive), following).encode(), seq=len(drive))
    assert T is not None and restored.detail["status"] == "tracked"
    d = se3_inverse(following.T_world_camera) @ T_world_map @ T
    assert np.linalg.norm(d[:3, 3]) < 0.04


def test_a_depth_session_extends_an_earlier_depth_sessions_map(settings: Settings) -> None:
    """``map_mode: extend`` for depth: the first frame localized in the saved keyframes' map, then mapped on
    (``Mapper3D.continuing``): one map whose saved keyframes come first, the new poses in the map's frame."""
    from conftest import depth_session_body
    from lidarslam.geometry.se3 import se3_inverse
    from lidarslam.sim.depth_camera import synthetic_frames

    client = TestClient(create_app(settings))
    db = client.app.state.db
    mapping, created, T_world_map = map_depth_room(client, settings)
    map_auth = auth(created["token"])
    map_ply = client.get(f"/api/v1/sessions/{created['id']}/map.ply", headers=map_auth).content
    old_keyframes = len(pickle.loads(load_checkpoint(db, created["id"])[1]).core.keyframes)  # type: ignore[index]

    body = {**depth_session_body(mapping[0]), "map": created["id"], "map_mode": "extend"}
    res = client.post("/api/v1/sessions", json=body, headers=map_auth)
    assert res.status_code == 201, res.text
    sid, token = res.json()["id"], res.json()["token"]
    drive = synthetic_frames(30, shape=(96, 128), noise_m=0.003, seed=4)[14:]
    upload_depth(client, sid, token, drive)
    Worker(db, settings).run(until_idle=True)

    status = client.get(f"/api/v1/sessions/{sid}", headers=auth(token)).json()
    assert status["errors"] == 0 and status["map"]["mode"] == "extend"
    assert status["localization"]["counts"] == {"not localized": 1, "global": 1}
    poses = client.get(f"/api/v1/sessions/{sid}/poses", headers=auth(token)).json()["poses"]
    # Found at the first frame, confirmed by the second (which starts the mapper with both), then mapping.
    assert poses[0]["pose"] is None and "being confirmed" in poses[0]["localization"]["reason"]
    assert poses[1]["localization"]["status"] == "global" and all("localization" not in p for p in poses[2:])
    for p, frame in zip(poses[1:], drive[1:], strict=True):
        d = se3_inverse(frame.T_world_camera) @ T_world_map @ np.asarray(p["pose"]).reshape(4, 4)
        assert np.linalg.norm(d[:3, 3]) < 0.04, (p["seq"], d)
    core = pickle.loads(load_checkpoint(db, sid)[1]).core  # type: ignore[index]
    assert core.relocalizer is None and core.mapper is not None
    sessions = [kf.session for kf in core.mapper.keyframes]
    assert sessions[:old_keyframes] == [0] * old_keyframes and sessions[old_keyframes:] and set(sessions) == {0, 1}
    live, _ = replay(client.get(f"/api/v1/sessions/{sid}/events?max_s=0.3", headers=auth(token)).text)
    assert live.fulls == 1  # the whole map once mapping began
    assert client.get(f"/api/v1/sessions/{created['id']}/map.ply", headers=map_auth).content == map_ply
    # A session that only localizes keeps no keyframes: extending its map is refused, naming the field.
    loc = client.post("/api/v1/sessions", json={**body, "map_mode": "localize"}, headers=map_auth).json()
    upload_depth(client, loc["id"], loc["token"], drive[:1])
    Worker(db, settings).run(until_idle=True)
    assert_refused(client.post("/api/v1/sessions", json={**body, "map": loc["id"]}, headers=auth(loc["token"])),
                   422, "map", "keeps no keyframes")  # fmt: skip


def test_a_depth_extension_pickled_before_it_is_localized_goes_on_alike() -> None:
    """The depth extend core checkpointed before any frame was localized (a frame without depth): pickled without
    its relocalization map (Open3D objects), the copy rebuilds it and maps on as the original."""
    from dataclasses import replace

    from lidarslam.depth3d.config import MapperConfig
    from lidarslam.depth3d.mapper import Mapper3D
    from lidarslam.service.in_map3d import Extension3D
    from lidarslam.sim.depth_camera import synthetic_frames

    mapper = Mapper3D(MapperConfig())
    for frame in synthetic_frames(30, shape=(96, 128), noise_m=0.003):
        mapper.add_frame(replace(frame, T_world_camera=None))
    original = Extension3D(mapper.saved_map())
    drive = [replace(f, T_world_camera=None) for f in synthetic_frames(30, shape=(96, 128), noise_m=0.003, seed=4)]
    assert original.add_frame(replace(drive[13], depth=np.zeros_like(drive[13].depth))) is None
    assert original.detail() is not None and original.detail()["status"] == "not localized"  # type: ignore[index]
    copy = pickle.loads(pickle.dumps(original))
    assert copy.relocalizer is not None and copy.relocalizer.map is None and copy.mapper is None
    assert original.add_frame(drive[14]) is None and copy.add_frame(drive[14]) is None  # found, to be confirmed
    twin = pickle.loads(pickle.dumps(copy))  # checkpointed with the found frame waiting for its confirmation
    for frame in drive[15:18]:
        a, b, c = original.add_frame(frame), copy.add_frame(frame), twin.add_frame(frame)
        assert a is not None and b is not None and c is not None and np.array_equal(a, b) and np.array_equal(a, c)
    assert copy.mapper is not None and len(copy.keyframes) >= len(mapper.keyframes)


@pytest.mark.browser
def test_the_viewer_draws_the_old_map_and_the_localized_path(live_server: Any, tmp_path: Path) -> None:
    """Headless Chromium on ``/view/{id}`` of a session localized in an earlier session's map: the old map's
    points and grid drawn, the localized path over them, the status line saying where and how well."""
    import base64
    import io

    from PIL import Image
    from test_viewer_browser import CHROMIUM, DevTools

    from lidarslam.service.client import ServiceClient
    from lidarslam.sim import sensors, simulate_sequence, worlds

    if CHROMIUM is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    sensor = sensors.RPLIDAR_A2
    path = worlds.office_path(MAPPED_SCANS)
    mapping = simulate_sequence(worlds.office(), sensor, path, np.random.default_rng(0))
    drive = simulate_sequence(worlds.office(), sensor, path[START : START + 15], np.random.default_rng(9))
    with ServiceClient(live_server.url) as client:
        body = lidar_session_body(sensor)
        map_sid = client.create_session(body.pop("kind"), **body)
        for i, scan in enumerate(mapping):
            client.upload_scan(map_sid, i, scan.ranges, scan.stamp, odom=tuple(scan.odom.as_vector()))
        client.wait_processed(map_sid, len(mapping), timeout_s=120)
        sid = client.create_session("lidar2d", **body, map=map_sid)  # the map session's token authorizes it
        for i, scan in enumerate(drive):
            client.upload_scan(sid, i, scan.ranges, scan.stamp, odom=tuple(scan.odom.as_vector()))
        client.wait_processed(sid, len(drive), timeout_s=60)
        poses = client.request("GET", f"/api/v1/sessions/{sid}/poses").json()["poses"]
        localized = len([p for p in poses if p["pose"] is not None])
        core = pickle.loads(load_checkpoint(live_server.app.state.db, map_sid)[1]).core  # type: ignore[index]
        map_points = sum(len(kf.points) for kf in core.keyframes)
        browser = DevTools(f"{live_server.url}/view/{sid}#token={client.token}", tmp_path)
        try:
            browser.wait_for(f"window.lidarslamViewer && lidarslamViewer.poses.length === {localized}"
                             " && lidarslamViewer.drawn && lidarslamViewer.localization !== null")  # fmt: skip
            assert browser.evaluate("lidarslamViewer.mapPoints") == map_points
            assert browser.evaluate("lidarslamViewer.gridCells") > 0
            assert browser.evaluate("lidarslamViewer.errors") == 0  # frames not localized are no errors
            assert browser.evaluate("lidarslamViewer.localization.status") == "tracked"
            browser.wait_for("document.getElementById('status').textContent.includes('localized in the map')")
            text = browser.evaluate("document.getElementById('status').textContent")
            assert f"the map of session {map_sid[:8]}: tracked, score" in str(text)
            shot = browser.call("Page.captureScreenshot", format="png")
        finally:
            browser.close()
    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(str(shot["data"])))).convert("RGB")).astype(int)
    area = img[100:, :, :]
    blue = ((area[:, :, 2] > 200) & (area[:, :, 0] < 120)).sum()  # the old map's points
    red = ((area[:, :, 0] > 200) & (area[:, :, 1] < 120)).sum()  # the localized path
    assert blue > 200 and red > 10


def test_a_database_of_the_previous_revision_upgrades_and_keeps_its_sessions(tmp_path: Path) -> None:
    """Migration 0005 on a database at 0004 holding a processed session: its poses read as before (no
    localization), sessions in a map can be created in it."""
    from alembic import command
    from alembic.config import Config
    from sqlalchemy import create_engine, text

    from conftest import sim_scans
    from lidarslam.service.db import MIGRATIONS_DIR

    url = f"sqlite:///{tmp_path / 'old.db'}"
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url)
    engine = create_engine(url)
    with engine.connect() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "0004")
        sid = {"sid": "a" * 32}
        conn.execute(text("INSERT INTO sessions (id, kind, token_sha256, params_json, name, created_at,"
                          " frames_received, next_seq, errors, updated_at, revoked)"
                          " VALUES (:sid, 'lidar2d', 'x', '{}', '', 0, 1, 1, 0, 0, 0)"), sid)  # fmt: skip
        conn.execute(text("INSERT INTO poses (session_id, seq, stamp, pose_json, processed_at, worker)"
                          " VALUES (:sid, 0, 0.5, '[1]', 0, 'w')"), sid)  # fmt: skip
        conn.commit()
    engine.dispose()
    settings = Settings(db_url=url, admin_token="admin-secret")
    client = TestClient(create_app(settings))  # migrates to the newest revision
    poses = client.get(f"/api/v1/sessions/{'a' * 32}/poses", headers=auth("admin-secret")).json()["poses"]
    assert poses == [{"seq": 0, "stamp": 0.5, "pose": [1], "error": None}]
    sensor, scans = sim_scans(12)
    created = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    upload(client, created["id"], created["token"], scans)
    Worker(client.app.state.db, settings).run(until_idle=True)
    res = client.post("/api/v1/sessions", json={**lidar_session_body(sensor), "map": created["id"]},
                      headers=auth(created["token"]))  # fmt: skip
    assert res.status_code == 201, res.text


@pytest.mark.browser
def test_the_3d_viewer_draws_the_old_point_map(live_server: Any, tmp_path: Path) -> None:
    """Headless Chromium (WebGL in software) on a depth session localized in an earlier depth session's map: the
    old point map whole, no mesh button, the status line."""
    from test_viewer_browser import CHROMIUM, WEBGL_FLAGS, DevTools

    from conftest import DEPTH_CONTENT_TYPE, depth_session_body, depth_upload
    from lidarslam.service.client import ServiceClient
    from lidarslam.sim.depth_camera import synthetic_frames

    if CHROMIUM is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    mapping = synthetic_frames(30, shape=(96, 128), noise_m=0.003)
    drive = synthetic_frames(30, shape=(96, 128), noise_m=0.003, seed=4)[14:20]
    with ServiceClient(live_server.url) as client:
        map_sid = client.create_session(**depth_session_body(mapping[0]))
        for i, frame in enumerate(mapping):
            client.upload(map_sid, depth_upload(i, frame).encode(), DEPTH_CONTENT_TYPE)
        client.wait_processed(map_sid, len(mapping), timeout_s=120)
        header = client.download(map_sid, "map.ply").split(b"end_header\n")[0].decode()
        map_points = int(header.split("element vertex ")[1].split()[0])
        body = depth_session_body(mapping[0])
        sid = client.create_session(body.pop("kind"), **body, map=map_sid)
        for i, frame in enumerate(drive):
            client.upload(sid, depth_upload(i, frame).encode(), DEPTH_CONTENT_TYPE)
        client.wait_processed(sid, len(drive), timeout_s=120)
        browser = DevTools(f"{live_server.url}/view/{sid}#token={client.token}", tmp_path, *WEBGL_FLAGS)
        try:
            browser.wait_for(f"window.lidarslamViewer && lidarslamViewer.poses.length === {len(drive)}"
                             " && lidarslamViewer.drawn", 60)  # fmt: skip
            assert browser.evaluate("lidarslamViewer.mapPoints") == map_points
            assert browser.evaluate("document.querySelector('[data-output=\"mesh.ply\"]')") is None
            browser.wait_for("document.getElementById('status').textContent.includes('localized in the map')")
        finally:
            browser.close()
