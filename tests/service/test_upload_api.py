"""Capture archive uploads (``/api/v1/uploads``): resumable chunks, exactly-once frames into a session that maps as
the offline mapper does, a restarted feeder that continues where it stopped, and hostile archives refused with a
4xx JSON error naming the entry while nothing is kept."""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import time
import zipfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from test_depth_imu_replay import offline_tum, write_capture

from conftest import sim_scans
from lidarslam.io.carmen import write_carmen
from lidarslam.service import uploads
from lidarslam.service.app import create_app
from lidarslam.service.captures import frame_upload, load_capture
from lidarslam.service.models import FrameRow, SessionRow, UploadChunkRow
from lidarslam.service.settings import Settings, UploadLimits


def zip_folder(folder: Path, *, top: str | None = None) -> bytes:
    """The folder's files as a deflated zip (under ``top/`` when given), as Finder's "Compress" makes it."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                rel = path.relative_to(folder).as_posix()
                zf.write(path, f"{top}/{rel}" if top else rel)
    return buf.getvalue()


def start(http: Any, data: bytes, name: str, *, sha: bool = True) -> tuple[str, dict[str, str]]:
    body = {"name": name, "size": len(data), **({"sha256": hashlib.sha256(data).hexdigest()} if sha else {})}
    res = http.post("/api/v1/uploads", json=body)
    assert res.status_code == 201, res.text
    return res.json()["id"], {"Authorization": "Bearer " + res.json()["token"]}


def assert_refused_and_nothing_stored(http: Any, data: bytes, status: int, message: str) -> None:
    """The whole archive in one chunk is answered ``status`` with ``message`` in its error; the upload is failed,
    and no session and no chunk are left in the database."""
    uid, auth = start(http, data, "capture.zip")
    res = http.put(f"/api/v1/uploads/{uid}?offset=0", content=data, headers=auth)
    assert res.status_code == status, res.text
    body = res.json()
    assert body["status"] == status and message in body["error"], body
    after = http.get(f"/api/v1/uploads/{uid}", headers=auth).json()
    assert after["state"] == "failed" and after["error"] == body["error"] and after["session"] is None
    with http.app.state.db.read() as s:
        assert s.scalar(select(func.count()).select_from(SessionRow)) == 0
        assert s.scalar(select(func.count()).select_from(UploadChunkRow)) == 0


def send_all(http: Any, uid: str, auth: dict[str, str], data: bytes, chunk: int) -> dict[str, Any]:
    body: dict[str, Any] = {}
    for offset in range(0, len(data), chunk):
        res = http.put(f"/api/v1/uploads/{uid}?offset={offset}", content=data[offset:offset + chunk], headers=auth)
        assert res.status_code == 200, res.text
        body = res.json()
    return body


def wait_state(http: Any, uid: str, auth: dict[str, str], state: str, timeout_s: float = 60) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        body: dict[str, Any] = http.get(f"/api/v1/uploads/{uid}", headers=auth).json()
        if body["state"] == state or time.monotonic() > deadline:
            assert body["state"] == state, body
            return body
        time.sleep(0.1)


def stored(app: Any, sid: str) -> list[tuple[int, str]]:
    with app.state.db.read() as s:
        return [tuple(r) for r in s.execute(select(FrameRow.seq, FrameRow.sha256).where(FrameRow.session_id == sid)
                              .order_by(FrameRow.seq))]  # fmt: skip


def expected(path: Path) -> list[tuple[int, str]]:
    """What ``lidarslam replay`` would upload for the capture (seq, sha256 of the stored bytes)."""
    from lidarslam.service.client import ImuChunker

    cap = load_capture(path)
    chunker = ImuChunker(cap.imu) if cap.imu is not None else None
    out = []
    for i, frame in enumerate(cap.frames):
        chunk = chunker.next(float(frame.stamp)) if chunker is not None else None
        out.append((i, hashlib.sha256(frame_upload(cap, i, frame, chunk).encode()).hexdigest()))
    return out


def test_a_zipped_stray_capture_resumes_exactly_once_and_maps_as_offline(live_server: object,
                                                                        tmp_path: Path) -> None:  # fmt: skip
    url = live_server.url  # type: ignore[attr-defined]
    capture = tmp_path / "sweep"
    write_capture(capture)
    data = zip_folder(capture, top="sweep")
    chunk = 16 * 1024
    assert len(data) > 4 * chunk
    with httpx.Client(base_url=url, timeout=60) as http:
        uid, auth = start(http, data, "sweep.zip")
        assert send_all(http, uid, auth, data[: 2 * chunk], chunk)["received"] == 2 * chunk
        # The answer to chunk 2 was lost: it is sent again, refused (409, nothing stored twice), and the client
        # asks where to go on.
        again = http.put(f"/api/v1/uploads/{uid}?offset={chunk}", content=data[chunk:2 * chunk], headers=auth)
        assert again.status_code == 409 and again.json()["field"] == "offset"
        assert f"send from offset {2 * chunk}" in again.json()["error"]
        received = http.get(f"/api/v1/uploads/{uid}", headers=auth).json()["received"]
        assert received == 2 * chunk
        rest = data[received:]
        for offset in range(0, len(rest), chunk):
            res = http.put(f"/api/v1/uploads/{uid}?offset={received + offset}", content=rest[offset:offset + chunk],
                           headers=auth)  # fmt: skip
            assert res.status_code == 200, res.text
        body = res.json()
        assert body["state"] in ("feeding", "done") and body["kind"] == "depth" and body["format"] == "stray"
        done = wait_state(http, uid, auth, "done")
        sid = done["session"]
        assert done["frames_fed"] == done["frames_total"] == 24
        app = live_server.app  # type: ignore[attr-defined]
        assert stored(app, sid) == expected(capture)  # every frame once, in order, as replay would send it
        with app.state.db.read() as s:
            assert s.scalar(select(func.count()).select_from(UploadChunkRow)) == 0  # the bytes are gone once fed
        from lidarslam.service.client import ServiceClient

        with ServiceClient(url, token=auth["Authorization"].split()[1]) as client:  # the upload's token views it
            client.wait_processed(sid, 24, timeout_s=120)
            tum = client.download(sid, "trajectory.tum").decode()
    assert tum == offline_tum(capture, tmp_path / "offline.tum", imu=True, every=1)


@pytest.fixture
def small(tmp_path: Path) -> Settings:
    limits = UploadLimits(max_entries=50, max_unpacked_bytes=1024 * 1024, stale_s=0.3)
    return Settings(db_url=f"sqlite:///{tmp_path / 'up.db'}", admin_token="admin-secret", uploads=limits)


def test_a_plain_log_upload_and_a_feeder_that_died_resumes(small: Settings, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    _, scans = sim_scans(40)
    log = tmp_path / "office.clf"
    write_carmen(log, scans)
    data = log.read_bytes()

    class Crash(BaseException):
        """The server process died here."""

    real = uploads.frame_upload

    def dying(capture: Any, seq: int, frame: Any, chunk: Any = None) -> Any:
        if seq == 17:
            raise Crash
        return real(capture, seq, frame, chunk)

    def run(self: uploads.Feeder) -> None:
        with contextlib.suppress(Crash):  # nothing recorded: as a killed process
            self.feed()

    monkeypatch.setattr(uploads, "frame_upload", dying)
    monkeypatch.setattr(uploads.Feeder, "run", run)
    with TestClient(create_app(small)) as http:
        uid, auth = start(http, data, "office.clf", sha=False)
        body = send_all(http, uid, auth, data, 100_000)
        assert body["kind"] == "lidar2d" and body["format"] == "carmen" and body["frames_total"] == 40
        sid = body["session"]
        time.sleep(0.3)
        first = stored(http.app, sid)
        assert 0 < len(first) <= 17
    monkeypatch.setattr(uploads, "frame_upload", real)
    monkeypatch.undo()
    time.sleep(small.uploads.stale_s)
    with TestClient(create_app(small)) as http:  # a new server on the same database
        done = wait_state(http, uid, auth, "done")
        assert done["frames_fed"] == 40
        assert stored(http.app, sid) == expected(log)
        with http.app.state.db.read() as s:
            assert s.get(SessionRow, sid).frames_received == 40  # each frame counted once


def test_a_complete_upload_whose_server_died_before_opening_the_session(
    small: Settings, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _, scans = sim_scans(12)
    log = tmp_path / "office.clf"
    write_carmen(log, scans)
    data = log.read_bytes()

    class Crash(BaseException):
        """The server process died here."""

    def dying(*_args: Any) -> Any:
        raise Crash

    http = TestClient(create_app(small))  # not entered: each request has its own event loop, a crash ends one
    uid, auth = start(http, data, "office.clf")
    monkeypatch.setattr(uploads, "prepare", dying)
    with pytest.raises(Crash):
        http.put(f"/api/v1/uploads/{uid}?offset=0", content=data, headers=auth)
    monkeypatch.undo()
    body = http.get(f"/api/v1/uploads/{uid}", headers=auth).json()
    assert body["state"] == "receiving" and body["received"] == len(data) and body["session"] is None
    time.sleep(small.uploads.stale_s)
    with TestClient(create_app(small)) as http:
        assert http.get(f"/api/v1/uploads/{uid}", headers=auth).json()["state"] in ("feeding", "done")
        done = wait_state(http, uid, auth, "done")
        assert stored(http.app, done["session"]) == expected(log)
        with http.app.state.db.read() as s:
            assert s.scalar(select(func.count()).select_from(SessionRow)) == 1


def bomb() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("depth/000000.png", b"\0" * (20 * 1024 * 1024))
    return buf.getvalue()


def archive(*entries: tuple[str, bytes], symlink: str | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, content in entries:
            zf.writestr(zipfile.ZipInfo(name), content)
        if symlink is not None:
            info = zipfile.ZipInfo(symlink)
            info.create_system = 3
            info.external_attr = 0o120777 << 16
            zf.writestr(info, "/etc/passwd")
    return buf.getvalue()


HOSTILE = {
    "zip-slip": (archive(("../evil.txt", b"x")), 422, "'../evil.txt' points outside the archive"),
    "deep zip-slip": (archive(("cap/depth/../../../x", b"x")), 422, "points outside the archive"),
    "absolute path": (archive(("/etc/cron.d/evil", b"x")), 422, "'/etc/cron.d/evil' has an absolute path"),
    "windows path": (archive(("C:\\evil.txt", b"x")), 422, "absolute path"),
    "symlink": (archive(("a.txt", b"x"), symlink="cap/link"), 422, "'cap/link' is a symbolic link"),
    "zip bomb": (bomb(), 413, "'depth/000000.png' inflates"),
    "many tiny files": (archive(*[(f"f{i:05d}", b"") for i in range(51)]), 413, "51 entries, more than the limit"),
    "too big unpacked": (archive(*[(f"f{i}.bin", os.urandom(400_000)) for i in range(3)]), 413,
                         "unpacks to more than 1048576 bytes (at entry 'f2.bin')"),
    "not a capture": (archive(("notes/hello.txt", b"hello")), 422, "no capture the readers know"),
    "empty archive": (archive(("emptydir/", b"")), 422, "holds no file"),
    "not a zip": (b"PK\x03\x04 this is not really a zip", 422, "not a readable zip archive"),
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_hostile_archives_are_refused_and_nothing_is_stored(small: Settings, case: str) -> None:
    data, status, message = HOSTILE[case]
    with TestClient(create_app(small)) as http:
        assert_refused_and_nothing_stored(http, data, status, message)


def test_declared_sizes_hashes_offsets_and_tokens_are_checked(small: Settings) -> None:
    with TestClient(create_app(replace(small, uploads=replace(small.uploads, max_archive_bytes=1000)))) as http:
        res = http.post("/api/v1/uploads", json={"name": "big.zip", "size": 1001})
        assert res.status_code == 413 and res.json()["field"] == "size"
        res = http.post("/api/v1/uploads", json={"name": "x.zip", "size": 10, "sha256": "nothex"})
        assert res.status_code == 422 and "sha256" in res.json()["error"]
        data = archive(("a.txt", b"hello"))
        uid, auth = start(http, data, "x.zip")
        assert http.put(f"/api/v1/uploads/{uid}?offset=5", content=b"abc", headers=auth).status_code == 409
        res = http.put(f"/api/v1/uploads/{uid}?offset=0", content=data + b"more", headers=auth)
        assert res.status_code == 413 and "past the" in res.json()["error"]
        other = http.post("/api/v1/uploads", json={"name": "y.zip", "size": 10}).json()["token"]
        res = http.put(f"/api/v1/uploads/{uid}?offset=0", content=data, headers={"Authorization": f"Bearer {other}"})
        assert res.status_code == 403
        assert http.get(f"/api/v1/uploads/{uid}").status_code == 401
        # Every byte arrived but not the ones hashed: refused, nothing kept.
        uid, auth = start(http, data, "x.zip")
        res = http.put(f"/api/v1/uploads/{uid}?offset=0", content=data[:-1] + b"\1", headers=auth)
        assert res.status_code == 422 and res.json()["field"] == "sha256"


def test_a_zipped_folder_holding_one_2d_log_beside_other_files(small: Settings, tmp_path: Path) -> None:
    _, scans = sim_scans(10)
    folder = tmp_path / "office"
    folder.mkdir()
    write_carmen(folder / "office.clf", scans)
    (folder / "office.relations").write_text("0.0 1.0 0.1 0 0 0 0 0.01\n")
    (folder / "README.md").write_text("# a recording\n")
    with TestClient(create_app(small)) as http:
        data = zip_folder(folder, top="office")
        uid, auth = start(http, data, "office.zip")
        body = send_all(http, uid, auth, data, 1 << 20)
        assert body["format"] == "carmen" and body["frames_total"] == 10
        assert stored(http.app, wait_state(http, uid, auth, "done")["session"]) == expected(folder / "office.clf")
        write_carmen(folder / "second.clf", scans)  # two logs: which one is not guessed
        data = zip_folder(folder, top="office")
        uid, auth = start(http, data, "office.zip")
        res = http.put(f"/api/v1/uploads/{uid}?offset=0", content=data, headers=auth)
        assert res.status_code == 422
        assert res.json()["error"] == "office.zip: 2 2D logs in one upload (office.clf, second.clf); upload one of them"


def test_abandoned_uploads_are_deleted_and_clear_all_clears_uploads(small: Settings) -> None:
    limits = replace(small.uploads, abandoned_s=0.2)
    with TestClient(create_app(replace(small, uploads=limits))) as http:
        data = archive(("a.txt", b"hello"))
        uid, auth = start(http, data, "left.zip")
        assert http.put(f"/api/v1/uploads/{uid}?offset=0", content=data[:10], headers=auth).status_code == 200
        time.sleep(0.3)
        other, _ = start(http, data, "new.zip")  # creating one deletes the abandoned one, chunks and all
        assert http.get(f"/api/v1/uploads/{uid}", headers=auth).status_code == 403
        with http.app.state.db.read() as s:
            assert s.scalar(select(func.count()).select_from(UploadChunkRow)) == 0
        admin = {"Authorization": "Bearer admin-secret"}
        assert http.delete("/api/v1/sessions", headers=admin).status_code == 200
        assert http.get(f"/api/v1/uploads/{other}", headers=admin).status_code == 404


def test_a_reader_that_breaks_is_one_refusal_not_a_500_at_every_get(
    small: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(path: Path) -> Any:
        raise ValueError("could not convert string to float: 'x'")

    monkeypatch.setattr(uploads, "load_capture", broken)
    with TestClient(create_app(small)) as http:
        data = b"FLASER 3 1 1 1 0 0 0 0 0 0 0 host 0\n"
        uid, auth = start(http, data, "broken.clf")
        res = http.put(f"/api/v1/uploads/{uid}?offset=0", content=data, headers=auth)
        assert res.status_code == 422 and "broken.clf: the capture could not be read (ValueError" in res.json()["error"]
        assert http.get(f"/api/v1/uploads/{uid}", headers=auth).json()["state"] == "failed"
