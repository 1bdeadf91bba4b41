"""A time budget per frame (issue 14, item 3): a frame that did not end hung the worker for good (other sessions
waited, the lapsed lease and DELETE did not stop it, the supervisor's next worker took the same session and hung
again). Now a frame still being mapped after ``frame_budget_s`` is stopped, recorded as failed with an error that
says so, and the session goes on from a pipeline rebuilt without it: the same poses as a session whose client had
declared that frame lost (``skip``), also after a worker that resumes from the stored frames.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from reliability_helpers import (
    auth,
    binary_headers,
    lidar_session_body,
    scan_binary,
    sim_scans,
    start_server,
)
from sqlalchemy import delete

from lidarslam.service.app import create_app
from lidarslam.service.frame_budget import FrameBudget, FrameOverBudget
from lidarslam.service.models import CheckpointRow
from lidarslam.service.pipeline_base import FramePipeline
from lidarslam.service.settings import Settings
from lidarslam.service.worker import Worker

HANG_SEQ, HANG_S, BUDGET_S = 5, 5.0, 0.3
# The costliest 2D config within the bounds (test_config_bounds): from the 11th scan on, 0.1-0.3 s a frame here.
COSTLY = {"frontend": {"icp_iterations": 50, "local_map_keyframes": 50, "map_voxel_m": 0.02, "restarts": 2},
          "keyframes": {"distance_m": 0.0, "angle_rad": 0.0},
          "loop_closure": {"every_n_keyframes": 1, "min_keyframe_gap": 10, "max_candidates": 4,
                           "base_radius_m": 20.0, "max_radius_m": 20.0, "base_window_rad": 1.0,
                           "max_window_rad": 1.0, "resolution_m": 0.05}}  # fmt: skip


@pytest.fixture
def hanging_frame(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Frame HANG_SEQ of every session changes the pipeline, then does not end (for HANG_S, so that a worker
    without a budget fails the test instead of hanging it)."""
    original = FramePipeline.add

    def add(self: FramePipeline, encoding: str, payload: bytes, *, seq: int | None = None) -> Any:
        out = original(self, encoding, payload, seq=seq)  # its scan is in the map: the state must be rolled back
        if seq == HANG_SEQ:
            end = time.monotonic() + HANG_S
            while time.monotonic() < end:
                time.sleep(0.005)
        return out

    monkeypatch.setattr(FramePipeline, "add", add)
    yield


def poses(client: TestClient, sid: str, token: str) -> dict[int, tuple[Any, Any]]:
    body = client.get(f"/api/v1/sessions/{sid}/poses?limit=10000", headers=auth(token)).json()
    return {p["seq"]: (p["pose"], p["error"]) for p in body["poses"]}


def test_a_frame_over_budget_is_stopped_recorded_and_left_out(tmp_path: Path, hanging_frame: None) -> None:
    settings = Settings(db_url=f"sqlite:///{tmp_path / 'budget.db'}", admin_token="a" * 24, checkpoint_every=5,
                        frame_budget_s=BUDGET_S)  # fmt: skip
    client = TestClient(create_app(settings))
    sensor, scans = sim_scans(18)
    hung = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
    skipped = client.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()

    def upload(first: int, stop: int) -> None:
        for i in range(first, stop):
            for s in (hung, skipped):
                if s is skipped and i == HANG_SEQ:
                    res = client.post(f"/api/v1/sessions/{s['id']}/skip", json={"seq": i}, headers=auth(s["token"]))
                else:
                    res = client.post(f"/api/v1/sessions/{s['id']}/frames", content=scan_binary(i, scans[i]),
                                      headers=binary_headers(s["token"]))  # fmt: skip
                assert res.status_code == 200, res.text[:200]

    upload(0, 12)
    worker = Worker(client.app.state.db, settings)
    t0 = time.monotonic()
    worker.run(until_idle=True)
    took = time.monotonic() - t0
    assert worker.stats.over_budget == 1 and took < HANG_S, (took, worker.stats)  # before: 5 s in one frame
    got, ref = poses(client, hung["id"], hung["token"]), poses(client, skipped["id"], skipped["token"])
    assert sorted(got) == list(range(12))
    pose, error = got[HANG_SEQ]
    assert pose is None and error is not None
    assert re.fullmatch(rf"frame {HANG_SEQ}: over its time budget of 0\.3 s: stopped after 0\.[34]\d s and left "
                        r"out of the map; the session goes on with the next frame", error), error  # fmt: skip
    status = client.get(f"/api/v1/sessions/{hung['id']}", headers=auth(hung["token"])).json()
    assert status["frames_processed"] == 12 and status["errors"] == 1 and status["last_error"] == error, status
    # The frames after it: as if the client had declared it lost (the scan it added was rolled back).
    assert all(got[q][0] == ref[q][0] and got[q][1] is None for q in range(12) if q != HANG_SEQ)

    # A worker that resumes from the stored frames alone (checkpoints gone) replays without the stopped frame.
    with client.app.state.db.session() as s:
        s.execute(delete(CheckpointRow))
    upload(12, 18)
    fresh = Worker(client.app.state.db, settings)
    t0 = time.monotonic()
    fresh.run(until_idle=True)
    assert fresh.stats.over_budget == 0 and time.monotonic() - t0 < HANG_S, fresh.stats  # the replay skipped it
    got, ref = poses(client, hung["id"], hung["token"]), poses(client, skipped["id"], skipped["token"])
    assert all(got[q][0] == ref[q][0] for q in range(12, 18))


def test_the_budget_never_interrupts_a_call_that_returned() -> None:
    """A call that ends just as the budget runs out either returns or raises FrameOverBudget, never an exception
    later in the caller's code."""
    budget = FrameBudget(0.002)
    stopped = ended = 0
    try:
        for _ in range(300):
            try:
                budget.run(lambda: time.sleep(0.0019))
                ended += 1
            except FrameOverBudget:
                stopped += 1
            for _ in range(2000):  # bytecodes where a late exception would land
                pass
        assert stopped + ended == 300
    finally:
        budget.close()
    assert FrameBudget(0).run(lambda: 7) == 7  # 0: no budget


def test_costly_frames_are_stopped_in_a_real_worker_and_other_sessions_go_on(tmp_path: Path) -> None:
    """``lidarslam serve`` with its worker process, ``LIDARSLAM_FRAME_BUDGET_S=0.08``: a session with the costliest
    config (its frames from the 11th on take 0.1-0.3 s) has its long frames stopped within the budget and ends
    processed; a session with the defaults (~5 ms a frame) uploading at 10 Hz meanwhile maps every frame."""
    sensor, scans = sim_scans(40)
    server = start_server(f"sqlite:///{tmp_path / 'real.db'}", tmp_path, worker=True,
                          env={"LIDARSLAM_FRAME_BUDGET_S": "0.08"})  # fmt: skip
    try:
        with httpx.Client(base_url=server.url, timeout=30) as http:
            costly = http.post("/api/v1/sessions", json={**lidar_session_body(sensor), "config": COSTLY}).json()
            plain = http.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
            for i in range(24):
                res = http.post(f"/api/v1/sessions/{costly['id']}/frames", content=scan_binary(i, scans[i]),
                                headers=binary_headers(costly["token"]))  # fmt: skip
                assert res.status_code == 200, res.text[:200]
            start = time.monotonic()
            for i, scan in enumerate(scans):
                time.sleep(max(0.0, start + i / 10 - time.monotonic()))
                res = http.post(f"/api/v1/sessions/{plain['id']}/frames", content=scan_binary(i, scan),
                                headers=binary_headers(plain["token"]))  # fmt: skip
                assert res.status_code == 200, res.text[:200]
            deadline = time.monotonic() + 60
            while True:
                done = [http.get(f"/api/v1/sessions/{s['id']}", headers=auth(s["token"])).json()
                        for s in (costly, plain)]  # fmt: skip
                if [d["frames_processed"] for d in done] == [24, 40]:
                    break
                assert time.monotonic() < deadline, (done, server.log.read_text()[-3000:])
                time.sleep(0.2)
            rows = [http.get(f"/api/v1/sessions/{s['id']}/poses?limit=1000", headers=auth(s["token"])).json()["poses"]
                    for s in (costly, plain)]  # fmt: skip
    finally:
        server.stop()
    errors = [p["error"] for p in rows[0] if p["error"]]
    assert len(errors) >= 3 and all("over its time budget of 0.08 s" in e for e in errors), errors
    took = [float(m.group(1)) for e in errors if (m := re.search(r"stopped after ([\d.]+) s", e))]
    assert len(took) == len(errors) and max(took) < 0.5, took  # stopped within the ICP's Python loop
    assert all(p["pose"] is not None and p["error"] is None for p in rows[1]), [p for p in rows[1] if p["error"]]


def test_the_worker_imports_the_native_libraries_before_its_first_frame() -> None:
    """A frame stopped over its budget in the middle of GTSAM's first import left GTSAM's types half registered:
    every later frame of the worker failed ('generic_type: type "KeyList" is already registered!'). The worker's
    warm-up imports GTSAM, small_gicp and Open3D before any frame, outside every budget."""
    import subprocess
    import sys

    code = ("import sys\nfrom lidarslam.service.pipelines import warm_up_pipelines\n"
            "assert not {'gtsam', 'small_gicp', 'open3d'} & set(sys.modules)\nwarm_up_pipelines()\n"
            "print(sorted({'gtsam', 'small_gicp', 'open3d'} & set(sys.modules)))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.split("\n")[-2] == "['gtsam', 'open3d', 'small_gicp']", out.stdout + out.stderr


class _Converting:
    """A pipeline whose ``add`` runs until the budget's stop lands, which it turns into a SystemError as numba's
    dispatcher does when the stop lands as a kernel returns; with ``at_once`` it raises that error at once."""

    def __init__(self, *, at_once: bool = False) -> None:
        self.at_once = at_once

    def add(self, encoding: str, payload: bytes, *, seq: int | None = None) -> Any:
        if self.at_once:
            raise SystemError("a pipeline bug")
        try:
            end = time.monotonic() + HANG_S
            while time.monotonic() < end:
                time.sleep(0.001)
        except FrameOverBudget as stop:
            raise SystemError("CPUDispatcher(<function grid_build>) returned a result with an exception set") from stop
        return None


def test_the_budget_landing_in_compiled_code_is_still_the_budget(tmp_path: Path) -> None:
    # CI, 2026-12-25: the stop landed as numba's dispatcher returned, which raised "SystemError: CPUDispatcher(...)
    # returned a result with an exception set": the frame was recorded as an internal error and the pipeline kept,
    # mid-frame, instead of rebuilt.
    settings = Settings(db_url=f"sqlite:///{tmp_path / 'cause.db'}", admin_token="a" * 24, frame_budget_s=BUDGET_S)
    worker = Worker(TestClient(create_app(settings)).app.state.db, settings)
    try:
        pose, error, stopped = worker._run_budgeted(_Converting(), 3, "binary", b"")  # type: ignore[arg-type]
        assert stopped and pose is None and error is not None and "over its time budget of 0.3 s" in error, error
        assert worker.stats.over_budget == 1
        pose, error, stopped = worker._run_budgeted(_Converting(at_once=True), 4, "binary", b"")  # type: ignore[arg-type]
        assert not stopped and error == "frame 4: internal error SystemError: a pipeline bug"
    finally:
        worker.budget.close()
