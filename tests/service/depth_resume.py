"""Exact resume of a depth session: a real ``lidarslam worker`` killed with SIGKILL between two checkpoints, then
another worker process resuming it, against an uninterrupted run of the same frames (shared by the SQLite and
the PostgreSQL tests)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from typing import Any

import numpy as np
from fastapi.testclient import TestClient
from live_replay import replay

from conftest import DEPTH_CONTENT_TYPE, depth_session_body, depth_upload
from lidarslam.cli.service import SINGLE_THREADED
from lidarslam.service.app import create_app
from lidarslam.service.settings import Settings

N_FRAMES = 30
CHECKPOINT_EVERY = 7
KILL_AT = 10  # processed frames: past the checkpoint after frame 6, before the one after frame 13


def depth_frames() -> list[Any]:
    from lidarslam.sim.depth_camera import synthetic_frames

    return synthetic_frames(N_FRAMES, shape=(48, 64), rate_hz=10.0)


def create_depth_session(client: TestClient, frames: list[Any]) -> tuple[str, dict[str, str]]:
    created = client.post("/api/v1/sessions", json=depth_session_body(frames[0])).json()
    return created["id"], {"Authorization": f"Bearer {created['token']}"}


def upload(client: TestClient, sid: str, auth: dict[str, str], frames: list[Any], seqs: range) -> None:
    for i in seqs:
        res = client.post(f"/api/v1/sessions/{sid}/frames", content=depth_upload(i, frames[i]).encode(),
                          headers={**auth, "Content-Type": DEPTH_CONTENT_TYPE})  # fmt: skip
        assert res.status_code == 200, res.text


def spawn(url: str) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "lidarslam.cli.main", "worker", "--db", url,
           "--checkpoint-every", str(CHECKPOINT_EVERY), "--lease-s", "1"]  # fmt: skip
    return subprocess.Popen(cmd, env={**os.environ, **SINGLE_THREADED}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip


def status(client: TestClient, sid: str, auth: dict[str, str]) -> dict[str, Any]:
    return dict(client.get(f"/api/v1/sessions/{sid}", headers=auth).json())


def run_until_final_checkpoint(client: TestClient, sid: str, auth: dict[str, str], proc: Any) -> None:
    deadline = time.monotonic() + 120
    while status(client, sid, auth)["checkpoint_seq"] != N_FRAMES - 1:
        assert proc.poll() is None, "the worker died"
        assert time.monotonic() < deadline, f"stuck at {status(client, sid, auth)}"
        time.sleep(0.05)


def assert_depth_resume_is_exact(ref_url: str, crash_url: str) -> None:
    """Same poses (to the bit), trajectory.tum, map.ply and live map as the uninterrupted run."""
    frames = depth_frames()
    ref, crash = TestClient(create_app(Settings(db_url=ref_url))), TestClient(create_app(Settings(db_url=crash_url)))
    (ref_sid, ref_auth), (sid, auth) = create_depth_session(ref, frames), create_depth_session(crash, frames)
    upload(ref, ref_sid, ref_auth, frames, range(N_FRAMES))  # the reference: one backlog, never interrupted
    procs = [spawn(ref_url), spawn(crash_url)]
    try:
        # Live, frame by frame: the worker checkpoints after frame CHECKPOINT_EVERY - 1, then processes the next
        # ones without (the next is due after frame 2 * CHECKPOINT_EVERY - 1, or after 1 s idle); SIGKILL right
        # after frame KILL_AT - 1 is committed, while that idle second runs.
        # On a loaded machine a checkpoint may come a frame or two late (the worker puts one off while the last
        # cost more than ~10 % of the time since): the kill waits for a frame past the newest checkpoint.
        for i in range(N_FRAMES - 5):
            upload(crash, sid, auth, frames, range(i, i + 1))
            deadline = time.monotonic() + 60
            while (now := status(crash, sid, auth))["frames_processed"] <= i:
                assert procs[1].poll() is None and time.monotonic() < deadline, "the worker does not process"
                time.sleep(0.002)
            if i + 1 >= KILL_AT and now["checkpoint_seq"] is not None and now["checkpoint_seq"] < i:
                break
        procs[1].send_signal(signal.SIGKILL)
        procs[1].wait(timeout=10)
        at_kill = status(crash, sid, auth)
        n, ckpt = at_kill["frames_processed"], at_kill["checkpoint_seq"]
        # Killed between checkpoints: the next worker restores frame `ckpt` and replays ckpt+1 .. n-1.
        assert n >= KILL_AT and ckpt is not None and ckpt < n - 1, at_kill
        upload(crash, sid, auth, frames, range(n, N_FRAMES))
        procs[1] = spawn(crash_url)  # another worker process (its own owner id) takes the session over
        run_until_final_checkpoint(crash, sid, auth, procs[1])
        run_until_final_checkpoint(ref, ref_sid, ref_auth, procs[0])
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=10)
    got = crash.get(f"/api/v1/sessions/{sid}/poses?limit=1000", headers=auth).json()["poses"]
    want = ref.get(f"/api/v1/sessions/{ref_sid}/poses?limit=1000", headers=ref_auth).json()["poses"]
    assert len(got) == len(want) == N_FRAMES
    first = next((i for i, (a, b) in enumerate(zip(got, want, strict=True)) if a["pose"] != b["pose"]), None)
    assert first is None, f"killed after {n} frames (checkpoint {ckpt}): poses differ from frame {first}"
    assert all(p["error"] is None for p in got)
    for name in ("trajectory.tum", "map.ply"):
        a = crash.get(f"/api/v1/sessions/{sid}/{name}", headers=auth)
        b = ref.get(f"/api/v1/sessions/{ref_sid}/{name}", headers=ref_auth)
        assert a.status_code == b.status_code == 200 and a.content == b.content, name
    live_got, _ = replay(crash.get(f"/api/v1/sessions/{sid}/events?follow=false", headers=auth).text)
    live_want, _ = replay(ref.get(f"/api/v1/sessions/{ref_sid}/events?follow=false", headers=ref_auth).text)
    assert live_got.seqs_covered[-1][1] == N_FRAMES - 1
    assert np.array_equal(live_got.cloud(), live_want.cloud()) and len(live_got.cloud()) > 0
    for c in (ref, crash):
        c.app.state.db.dispose()  # type: ignore[attr-defined]
