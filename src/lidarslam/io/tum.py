"""TUM trajectory files (``stamp tx ty tz qx qy qz qw`` per line), as evo reads them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lidarslam.errors import ReaderError, WriterError
from lidarslam.geometry.se3 import matrix_from_quaternion, quaternions_from_matrices
from lidarslam.geometry.trajectory import Trajectory


def write_tum(path: str | Path, trajectory: Trajectory) -> None:
    """Write one line per pose; stamps with microsecond precision, positions in metres."""
    lines = []
    quaternions = quaternions_from_matrices(trajectory.poses)
    for stamp, T, q in zip(trajectory.stamps, trajectory.poses, quaternions, strict=True):
        t = T[:3, 3]
        lines.append(
            f"{stamp:.6f} {t[0]:.6f} {t[1]:.6f} {t[2]:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
        )
    try:
        Path(path).write_text("".join(lines))
    except OSError as err:
        raise WriterError(f"{path}: cannot write trajectory: {err.strerror}") from err


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM file; ``#`` comments and blank lines are skipped; stamps must increase."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ReaderError(f"{p}: cannot read trajectory: {err}") from err
    stamps: list[float] = []
    poses: list[np.ndarray] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        if len(fields) != 8:
            raise ReaderError(f"{p}:{lineno}: a TUM line has 8 fields (stamp tx ty tz qx qy qz qw), got {len(fields)}")
        try:
            values = [float(f) for f in fields]
        except ValueError as err:
            raise ReaderError(f"{p}:{lineno}: non-numeric field: {err}") from err
        if not np.all(np.isfinite(values)):
            raise ReaderError(f"{p}:{lineno}: NaN or inf in a TUM line")
        if stamps and values[0] <= stamps[-1]:
            raise ReaderError(f"{p}:{lineno}: stamp {values[0]} does not increase (previous {stamps[-1]})")
        try:
            poses.append(matrix_from_quaternion(values[1:4], values[4:8]))
        except Exception as err:
            raise ReaderError(f"{p}:{lineno}: invalid quaternion: {err}") from err
        stamps.append(values[0])
    if not stamps:
        raise ReaderError(f"{p}: no poses in trajectory file")
    return Trajectory(np.array(stamps), np.stack(poses))
