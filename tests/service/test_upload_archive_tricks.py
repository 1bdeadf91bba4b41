"""Capture archives (``/api/v1/uploads``) crafted byte by byte past what ``zipfile`` writes: a name twice (or twice
by case), the encrypted flag, FIFO and device entries, a size declared smaller than the data (a zip bomb hiding
behind its header), a local header naming ``../`` where the central directory names a file inside, central entries
sharing one record, a NUL in a name. Each refused 4xx with JSON naming the entry, the upload failed, no session and
no chunk kept, the unpacking folder removed, and nothing written outside it (tests/service/test_upload_api.py has
the plain cases: zip-slip, absolute paths, symbolic links, a zip bomb, too many or too big entries). And a client
opening more uploads than its quota without finishing them."""

from __future__ import annotations

import io
import os
import stat
import struct
import tempfile
import warnings
import zipfile
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from test_upload_api import assert_refused_and_nothing_stored

from lidarslam.service.app import create_app
from lidarslam.service.archive import unpack
from lidarslam.service.models import UploadRow
from lidarslam.service.settings import Settings, UploadLimits
from lidarslam.service.upload_checks import UploadError

LIMITS = UploadLimits(max_entries=50, max_unpacked_bytes=1024 * 1024, stale_s=0.3)
CENTRAL, LOCAL, END = b"PK\x01\x02", b"PK\x03\x04", b"PK\x05\x06"  # the zip format's record signatures


def zipped(*entries: tuple[str | zipfile.ZipInfo, bytes], method: int = zipfile.ZIP_STORED) -> bytearray:
    buf = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(buf, "w", method) as zf:
        warnings.simplefilter("ignore")  # "Duplicate name": the point of one case
        for info, data in entries:
            zf.writestr(info, data)
    return bytearray(buf.getvalue())


def duplicate() -> bytes:
    return bytes(zipped(("cap/a.txt", b"first"), ("cap/a.txt", b"second")))


def same_but_case() -> bytes:
    return bytes(zipped(("cap/Depth/000000.png", b"x"), ("cap/depth/000000.png", b"y")))


def encrypted() -> bytes:
    """The general-purpose flag's bit 0 set in both headers (zipfile cannot write encrypted entries)."""
    data = zipped(("cap/a.txt", b"secret"))
    for signature, flag_at in ((LOCAL, 6), (CENTRAL, 8)):
        at = data.find(signature)
        struct.pack_into("<H", data, at + flag_at, struct.unpack_from("<H", data, at + flag_at)[0] | 0x1)
    return bytes(data)


def special_file(mode: int) -> bytes:
    info = zipfile.ZipInfo("cap/depth/000000.png")
    info.create_system = 3  # Unix: external_attr's high 16 bits are st_mode
    info.external_attr = (mode | 0o644) << 16
    return bytes(zipped((info, b"")))


def declared_smaller() -> bytes:
    """20 MiB of zeros deflated to ~20 KB, declared (both headers) as twice that: past the ratio and total checks."""
    data = zipped(("cap/zeros.bin", b"\0" * (20 * 1024 * 1024)), method=zipfile.ZIP_DEFLATED)
    central = data.find(CENTRAL)
    declared = 2 * struct.unpack_from("<I", data, central + 20)[0]  # compressed size
    struct.pack_into("<I", data, central + 24, declared)  # uncompressed size, central directory
    struct.pack_into("<I", data, data.find(LOCAL) + 22, declared)  # and local header
    return bytes(data)


def local_name_escapes() -> bytes:
    """The central directory (what is checked) says ``xx/evil.txt``; the local header, before the data,
    ``../evil.txt``."""
    data = zipped(("xx/evil.txt", b"x"))
    at = data.find(b"xx/evil.txt")  # the local header comes first
    data[at:at + 11] = b"../evil.txt"
    return bytes(data)


def shared_record() -> bytes:
    """Three central entries (f0, f1, f2) pointing at one 400 kB record: 1.2 MB declared from a 400 kB archive, the
    shape of the overlapping-entries zip bomb."""
    data = zipped(("f0", os.urandom(400_000)))
    central, end = data.find(CENTRAL), data.find(END)
    entry = bytes(data[central:end])
    entries = entry + entry.replace(b"f0", b"f1") + entry.replace(b"f0", b"f2")
    tail = bytearray(data[end:])
    struct.pack_into("<HHI", tail, 8, 3, 3, len(entries))  # entries on this disk, in all, directory size
    return bytes(data[:central]) + entries + bytes(tail)


TRICKS = {
    "a name twice": (duplicate(), 422, "archive entry 'cap/a.txt' appears twice"),
    "a name twice but for case": (same_but_case(), 422, "archive entry 'cap/depth/000000.png' appears twice"),
    "encrypted": (encrypted(), 422, "archive entry 'cap/a.txt' is encrypted"),
    "FIFO": (special_file(stat.S_IFIFO), 422, "'cap/depth/000000.png' is not a regular file"),
    "character device": (special_file(stat.S_IFCHR), 422, "'cap/depth/000000.png' is not a regular file"),
    "size declared smaller than the data": (declared_smaller(), 422, "Bad CRC-32 for file 'cap/zeros.bin'"),
    "local header names ../": (local_name_escapes(), 422, "File name in directory 'xx/evil.txt' and header"),
    "central entries sharing one record": (shared_record(), 413,
                                           "unpacks to more than 1048576 bytes (at entry 'f2')"),
}


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return Settings(db_url=f"sqlite:///{tmp_path / 'up.db'}", admin_token="admin-secret", uploads=LIMITS)


@pytest.mark.parametrize("case", list(TRICKS))
def test_crafted_archives_are_refused_naming_the_entry(settings: Settings, tmp_path: Path, case: str,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    data, status, message = TRICKS[case]
    scratch = tmp_path / "tmp"  # where the server unpacks (tempfile.mkdtemp)
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    with TestClient(create_app(settings)) as http:
        assert_refused_and_nothing_stored(http, data, status, message)
    assert list(scratch.iterdir()) == [], "the unpacking folder was left behind"
    assert list(tmp_path.rglob("evil.txt")) == []


def test_a_lying_size_writes_no_more_than_declared_and_a_nul_cuts_the_name(tmp_path: Path) -> None:
    """Below the API: what :func:`unpack` leaves on disk. zipfile stops inflating at the declared size and then
    refuses the CRC, so archive.py's own count of the bytes written is a second guard; zipfile cuts a name at its NUL
    (``cap/a.txt\\0/../../../../evil`` is ``cap/a.txt``), so archive.py's NUL check is one too."""
    for case, data in (("lying", declared_smaller()), ("nul", zipped(("cap/a.txtX/../../../../evil", b"hello")))):
        (tmp_path / case / "files").mkdir(parents=True)
        (tmp_path / case / "upload.bin").write_bytes(bytes(data).replace(b"a.txtX/", b"a.txt\0/"))
    lying = tmp_path / "lying"
    with pytest.raises(UploadError, match="Bad CRC-32"):
        unpack(lying / "upload.bin", "capture.zip", lying / "files", LIMITS)
    declared = zipfile.ZipFile(lying / "upload.bin").getinfo("cap/zeros.bin").file_size
    assert sum(p.stat().st_size for p in (lying / "files").rglob("*") if p.is_file()) <= declared

    nul = tmp_path / "nul"
    unpack(nul / "upload.bin", "capture.zip", nul / "files", LIMITS)
    assert sorted(str(p.relative_to(nul)) for p in nul.rglob("*") if p.is_file()) == ["files/cap/a.txt", "upload.bin"]
    assert (nul / "files" / "cap" / "a.txt").read_bytes() == b"hello"
    assert list(tmp_path.rglob("evil")) == []


def test_a_client_opening_uploads_it_never_finishes_is_stopped_at_its_quota(settings: Settings) -> None:
    with TestClient(create_app(settings)) as http:
        data = zipped(("cap/a.txt", b"hello"))
        body = {"name": "capture.zip", "size": len(data)}
        for _ in range(settings.uploads.max_open_per_client):
            assert http.post("/api/v1/uploads", json=body).status_code == 201
        res = http.post("/api/v1/uploads", json=body)
        assert res.status_code == 429 and res.json()["field"] == "uploads", res.text
        assert "8 uploads still receiving, the limit" in res.json()["error"]
        with http.app.state.db.read() as s:  # nothing opened for the refused one
            assert s.scalar(select(func.count()).select_from(UploadRow)) == settings.uploads.max_open_per_client
