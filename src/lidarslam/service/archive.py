"""Unpack an uploaded capture safely: a zip (or one plain log file) into a private folder, then find the capture.

Every entry is checked before any byte is written (:func:`check_entries`): at most ``max_entries`` entries (a
million tiny files is refused from the central directory alone), their sizes added up at most
``max_unpacked_bytes``, no entry inflating more than ``max_ratio`` times (a zip bomb), no absolute path, drive
letter or ``..`` (zip-slip), no symbolic link or device. While extracting, the bytes written are counted against
what the entries declared, so a lying header cannot write more. Each refusal is an :class:`UploadError` (413 for
sizes, 422 for contents) naming the entry.
"""

from __future__ import annotations

import shutil
import stat
import zipfile
from pathlib import Path, PurePosixPath

from lidarslam.service.settings import UploadLimits
from lidarslam.service.upload_checks import UploadError

BOMB_MIN_BYTES = 1024 * 1024  # small entries may compress well (a CSV of zeros) without being a bomb
JUNK = ("__MACOSX", ".DS_Store", "Thumbs.db")  # what Finder and Explorer add to a zip or a folder
COPY_BYTES = 1024 * 1024


def entry_path(info: zipfile.ZipInfo) -> PurePosixPath | None:
    """The entry's relative path inside the archive (None for a directory); UploadError for one that leaves it."""
    raw = info.filename
    name = raw.replace("\\", "/")
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        raise UploadError(f"archive entry {raw!r} has an absolute path; entries must stay inside the archive",
                          422, "archive")  # fmt: skip
    parts = [p for p in name.split("/") if p not in ("", ".")]
    if ".." in parts:
        raise UploadError(f"archive entry {raw!r} points outside the archive (..)", 422, "archive")
    if "\x00" in name:
        raise UploadError(f"archive entry {raw!r} has a NUL byte in its name", 422, "archive")
    mode = info.external_attr >> 16  # Unix st_mode; many zip writers set the permission bits only (type 0)
    if info.create_system == 3 and stat.S_IFMT(mode) and not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
        what = "a symbolic link" if stat.S_ISLNK(mode) else "not a regular file"
        raise UploadError(f"archive entry {raw!r} is {what}; only files and folders are unpacked", 422, "archive")
    if info.is_dir() or not parts:
        return None
    return PurePosixPath(*parts)


def check_entries(archive: zipfile.ZipFile, limits: UploadLimits) -> list[tuple[zipfile.ZipInfo, PurePosixPath]]:
    """The files to unpack with their paths, after every check of the module docstring."""
    infos = archive.infolist()
    if len(infos) > limits.max_entries:
        raise UploadError(f"the archive has {len(infos)} entries, more than the limit of {limits.max_entries}",
                          413, "archive")  # fmt: skip
    files: list[tuple[zipfile.ZipInfo, PurePosixPath]] = []
    total = 0
    seen: set[str] = set()
    for info in infos:
        path = entry_path(info)
        if path is None or path.parts[0] in JUNK or path.name in JUNK:
            continue
        key = str(path).lower()
        if key in seen:
            raise UploadError(f"archive entry {info.filename!r} appears twice", 422, "archive")
        seen.add(key)
        if info.flag_bits & 0x1:
            raise UploadError(f"archive entry {info.filename!r} is encrypted", 422, "archive")
        ratio = info.file_size / max(info.compress_size, 1)
        if info.file_size > BOMB_MIN_BYTES and ratio > limits.max_ratio:
            raise UploadError(f"archive entry {info.filename!r} inflates {ratio:.0f} times ({info.compress_size} to "
                              f"{info.file_size} bytes), beyond the limit of {limits.max_ratio:g}: a zip bomb?",
                              413, "archive")  # fmt: skip
        total += info.file_size
        if total > limits.max_unpacked_bytes:
            raise UploadError(f"the archive unpacks to more than {limits.max_unpacked_bytes} bytes (at entry "
                              f"{info.filename!r})", 413, "archive")  # fmt: skip
        files.append((info, path))
    if not files:
        raise UploadError("the archive holds no file", 422, "archive")
    return files


def unpack(source: Path, name: str, dest: Path, limits: UploadLimits) -> None:
    """Unpack the upload ``source`` (a zip, or else one plain file called ``name``) into the empty folder ``dest``."""
    if not zipfile.is_zipfile(source):
        plain = PurePosixPath(name.replace("\\", "/")).name
        if plain in ("", ".", "..") or name.lower().endswith(".zip"):
            raise UploadError(f"{name!r} is not a readable zip archive", 422, "archive")
        shutil.copyfile(source, dest / plain)
        return
    try:
        with zipfile.ZipFile(source) as archive:
            for info, path in check_entries(archive, limits):
                target = dest.joinpath(*path.parts)
                target.parent.mkdir(parents=True, exist_ok=True)
                written = 0
                with archive.open(info) as src, open(target, "wb") as out:
                    while block := src.read(COPY_BYTES):
                        written += len(block)
                        if written > info.file_size:  # the header lied about the size
                            raise UploadError(f"archive entry {info.filename!r} holds more than the {info.file_size}"
                                              " bytes its header declares", 422, "archive")  # fmt: skip
                        out.write(block)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, EOFError) as err:
        raise UploadError(f"{name!r} is not a readable zip archive: {err}", 422, "archive") from err


def capture_root(folder: Path) -> Path:
    """Where the capture is in an unpacked folder: down through folders that hold only one folder, then that
    folder, or its one file when it holds a single file (a 2D log)."""
    here = folder
    while True:
        entries = [p for p in here.iterdir() if p.name not in JUNK and not p.name.startswith("._")]
        if len(entries) == 1 and entries[0].is_dir():
            here = entries[0]
            continue
        if len(entries) == 1 and entries[0].is_file():
            return entries[0]
        return here
