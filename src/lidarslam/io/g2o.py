"""g2o pose-graph text files (2D): ``VERTEX_SE2 id x y theta`` and
``EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33`` (the upper triangle of the information matrix)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ReaderError, WriterError
from lidarslam.geometry import SE2

_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


@dataclass(frozen=True)
class G2oEdge:
    """A relative pose ``T_i_j`` with its (3, 3) information of (x, y, theta)."""

    i: int
    j: int
    T_i_j: SE2
    information: NDArray[np.float64]


def write_g2o(path: str | Path, poses: Sequence[SE2], edges: Sequence[G2oEdge], *, fix_first: bool = True) -> None:
    """Write vertices 0..N-1 and the edges; ``FIX 0`` holds the first vertex."""
    lines = [f"VERTEX_SE2 {k} {p.x:.9f} {p.y:.9f} {p.theta:.9f}" for k, p in enumerate(poses)]
    if fix_first and poses:
        lines.append("FIX 0")
    for e in edges:
        if not (0 <= e.i < len(poses) and 0 <= e.j < len(poses)):
            raise WriterError(f"{path}: edge ({e.i}, {e.j}) refers to a missing vertex ({len(poses)} vertices)")
        info = " ".join(f"{e.information[a, b]:.9g}" for a, b in _UPPER)
        t = e.T_i_j
        lines.append(f"EDGE_SE2 {e.i} {e.j} {t.x:.9f} {t.y:.9f} {t.theta:.9f} {info}")
    try:
        Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
    except OSError as err:
        raise WriterError(f"{path}: cannot write g2o: {err.strerror}") from err


def read_g2o(path: str | Path) -> tuple[list[SE2], list[G2oEdge]]:
    """Read VERTEX_SE2 and EDGE_SE2 lines (vertex ids must be 0..N-1); other lines are ignored."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except OSError as err:
        raise ReaderError(f"{p}: cannot read g2o: {err.strerror}") from err
    vertices: dict[int, SE2] = {}
    edges: list[G2oEdge] = []
    for lineno, line in enumerate(lines, start=1):
        t = line.split()
        if not t:
            continue
        try:
            if t[0] == "VERTEX_SE2":
                vertices[int(t[1])] = SE2(float(t[2]), float(t[3]), float(t[4]))
            elif t[0] == "EDGE_SE2":
                if len(t) != 12:
                    raise ReaderError(f"{p}:{lineno}: EDGE_SE2 has 12 fields, got {len(t)}")
                info = np.zeros((3, 3))
                for (a, b), v in zip(_UPPER, t[6:12], strict=True):
                    info[a, b] = info[b, a] = float(v)
                edges.append(G2oEdge(int(t[1]), int(t[2]), SE2(float(t[3]), float(t[4]), float(t[5])), info))
        except (ValueError, IndexError) as err:
            raise ReaderError(f"{p}:{lineno}: bad {t[0]} line: {err}") from err
    if sorted(vertices) != list(range(len(vertices))):
        raise ReaderError(f"{p}: vertex ids are not 0..{len(vertices) - 1}")
    return [vertices[k] for k in range(len(vertices))], edges
