"""A capture's records must not make a reader open files outside the capture folder (raw ARKit dumps name
every frame's depth and confidence files by a path relative to the folder)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError
from lidarslam.io.arkit_raw import read_arkit_raw


def write_dump(root: Path, n: int = 3, w: int = 8, h: int = 6) -> list[dict[str, object]]:
    """A valid raw ARKit dump of ``n`` frames; returns its records (also written to frames.jsonl)."""
    (root / "depth").mkdir(parents=True)
    K = [[7.0, 0.0, w / 2], [0.0, 7.0, h / 2], [0.0, 0.0, 1.0]]
    records: list[dict[str, object]] = []
    for i in range(n):
        np.full((h, w), 1.5 + 0.1 * i, dtype="<f4").tofile(root / "depth" / f"{i}.float32")
        records.append({"timestamp": 0.1 * i, "depth_path": f"depth/{i}.float32", "depth_width": w,
                        "depth_height": h, "intrinsics_depth": K, "camera_to_world": np.eye(4).tolist()})  # fmt: skip
    save(root, records)
    return records


def save(root: Path, records: list[dict[str, object]]) -> None:
    (root / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


def test_paths_inside_the_folder_are_read(tmp_path: Path) -> None:
    root = tmp_path / "dump"
    write_dump(root)
    cap = read_arkit_raw(root)
    assert len(cap.frames) == 3 and float(cap.frames[2].depth[0, 0]) == pytest.approx(1.7)


@pytest.mark.parametrize("key", ["depth_path", "confidence_path"])
@pytest.mark.parametrize("kind", ["dotdot", "absolute", "symlink"])
def test_a_path_escaping_the_folder_is_refused_naming_the_frame(tmp_path: Path, key: str, kind: str) -> None:
    root = tmp_path / "dump"
    records = write_dump(root)
    outside = tmp_path / "secret.float32"
    np.zeros(48, dtype="<f4").tofile(outside)  # a file the reader could read if it followed the path
    if kind == "dotdot":
        bad = "../secret.float32"
    elif kind == "absolute":
        bad = str(outside)
    else:
        (root / "depth" / "link.float32").symlink_to(outside)
        bad = "depth/link.float32"
    records[1][key] = bad
    save(root, records)
    with pytest.raises(ReaderError) as err:
        read_arkit_raw(root)
    message = str(err.value)
    assert "frames.jsonl:2" in message and "frame 1" in message and key in message and "outside" in message


def test_a_nul_byte_in_a_path_is_a_reader_error(tmp_path: Path) -> None:
    root = tmp_path / "dump"
    records = write_dump(root)
    records[0]["depth_path"] = "depth/0.float32\x00.txt"
    save(root, records)
    with pytest.raises(ReaderError, match="frame 0"):
        read_arkit_raw(root)
