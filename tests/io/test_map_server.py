"""ROS map_server PGM/PNG + YAML writer: roundtrip, orientation, trinary values."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError, WriterError
from lidarslam.io.map_server import FREE, OCCUPIED, UNKNOWN, read_map_server, read_pgm, write_map_server, write_pgm


def _probabilities() -> tuple[np.ndarray, np.ndarray]:
    p = np.full((4, 6), 0.5)
    p[0, 0] = 0.9  # bottom-left cell (row 0 = lowest y): occupied
    p[3, 5] = 0.05  # top-right: free
    p[1, 2] = 0.4  # between the thresholds: unknown
    seen = np.ones_like(p, dtype=bool)
    seen[2, 2] = False
    p[2, 2] = 0.99  # never observed: unknown whatever its value
    return p, seen


@pytest.mark.parametrize("fmt", ["pgm", "png"])
def test_roundtrip_orientation_and_values(tmp_path: Path, fmt: str) -> None:
    p, seen = _probabilities()
    image_path = write_map_server(tmp_path / "map.yaml", p, 0.05, (-1.5, 2.25), observed=seen, image_format=fmt)
    assert image_path.name == f"map.{fmt}"
    m = read_map_server(tmp_path / "map.yaml")
    assert m.image.shape == (4, 6)
    assert m.image[3, 0] == OCCUPIED  # bottom row of the map is the last image row
    assert m.image[0, 5] == FREE
    assert m.image[2, 2] == UNKNOWN and m.image[1, 2] == UNKNOWN
    assert m.resolution_m == pytest.approx(0.05)
    assert m.origin == (-1.5, 2.25, 0.0)
    assert (m.occupied_thresh, m.free_thresh, m.negate, m.mode) == (0.65, 0.196, 0, "trinary")
    yaml = (tmp_path / "map.yaml").read_text()
    for key in ("image:", "resolution:", "origin:", "negate:", "occupied_thresh:", "free_thresh:", "mode: trinary"):
        assert key in yaml


def test_pgm_header_and_errors(tmp_path: Path) -> None:
    img = np.arange(12, dtype=np.uint8).reshape(3, 4)
    write_pgm(tmp_path / "a.pgm", img)
    assert (tmp_path / "a.pgm").read_bytes().startswith(b"P5\n")
    assert np.array_equal(read_pgm(tmp_path / "a.pgm"), img)
    (tmp_path / "plain.pgm").write_bytes(b"P2\n# a comment\n2 2\n255\n0 205 254 7\n")  # plain PGM reads too
    assert np.array_equal(read_pgm(tmp_path / "plain.pgm"), [[0, 205], [254, 7]])
    (tmp_path / "colour.pgm").write_bytes(b"P6\n1 1\n255\n\x00\x01\x02")
    with pytest.raises(ReaderError, match=r"colour\.pgm: only 8-bit greyscale PGM \(P5 or P2"):
        read_pgm(tmp_path / "colour.pgm")
    (tmp_path / "cut.pgm").write_bytes((tmp_path / "a.pgm").read_bytes()[:-3])
    with pytest.raises(ReaderError, match=r"cut\.pgm: truncated"):
        read_pgm(tmp_path / "cut.pgm")
    (tmp_path / "junk.pgm").write_bytes(b"hello")
    with pytest.raises(ReaderError, match=r"junk\.pgm: not a PGM"):
        read_pgm(tmp_path / "junk.pgm")
    with pytest.raises(ReaderError, match=r"missing\.pgm: cannot read PGM"):
        read_pgm(tmp_path / "missing.pgm")
    with pytest.raises(WriterError, match="cannot write PGM"):
        write_pgm(tmp_path / "no" / "dir.pgm", img)
    with pytest.raises(WriterError, match="format"):
        write_map_server(tmp_path / "m.yaml", np.zeros((2, 2)), 0.05, (0.0, 0.0), image_format="jpg")
