"""g2o 2D pose-graph files: roundtrip of vertices, edges and information."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError, WriterError
from lidarslam.geometry import SE2
from lidarslam.io.g2o import G2oEdge, read_g2o, write_g2o


def test_roundtrip(tmp_path: Path) -> None:
    poses = [SE2(0.0, 0.0, 0.0), SE2(1.0, 0.5, 0.3), SE2(2.0, -1.0, -3.0)]
    info = np.array([[100.0, 1.0, 2.0], [1.0, 200.0, 3.0], [2.0, 3.0, 900.0]])
    edges = [G2oEdge(0, 1, poses[0].between(poses[1]), info), G2oEdge(2, 0, SE2(0.1, 0.2, 0.3), np.eye(3))]
    write_g2o(tmp_path / "g.g2o", poses, edges)
    text = (tmp_path / "g.g2o").read_text()
    assert text.count("VERTEX_SE2") == 3 and text.count("EDGE_SE2") == 2 and "FIX 0" in text
    assert "EDGE_SE2 0 1" in text and " 100 1 2 200 3 900" in text
    back_poses, back_edges = read_g2o(tmp_path / "g.g2o")
    assert all(a.between(b).translation_norm < 1e-8 for a, b in zip(poses, back_poses, strict=True))
    assert np.allclose(back_edges[0].information, info)
    assert back_edges[1].i == 2 and back_edges[1].j == 0


def test_errors(tmp_path: Path) -> None:
    with pytest.raises(WriterError, match="missing vertex"):
        write_g2o(tmp_path / "g.g2o", [SE2()], [G2oEdge(0, 1, SE2(), np.eye(3))])
    (tmp_path / "bad.g2o").write_text("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 2\n")
    with pytest.raises(ReaderError, match=r"bad.g2o:2"):
        read_g2o(tmp_path / "bad.g2o")
