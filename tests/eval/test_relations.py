"""The Kümmerle et al. (2009) relation metric on trajectories with known errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import EvalError
from lidarslam.eval.relations import read_relations, relation_errors
from lidarslam.geometry import SE2
from lidarslam.geometry.trajectory import Trajectory


def _truth(n: int = 30) -> tuple[np.ndarray, list[SE2]]:
    stamps = 100.0 + 0.25 * np.arange(n)
    poses = [SE2(0.3 * k, 0.1 * math.sin(k), 0.05 * k) for k in range(n)]
    return stamps, poses


def _write(path: Path, stamps: np.ndarray, poses: list[SE2], pairs: list[tuple[int, int]], shift: float = 0.0) -> Path:
    lines = ["# t1 t2 x y z roll pitch yaw"]
    for i, j in pairs:
        rel = poses[i].between(poses[j])
        lines.append(f"{stamps[i] + shift:.6f} {stamps[j] + shift:.6f} {rel.x:.9f} {rel.y:.9f} 0 0 0 {rel.theta:.9f}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_exact_trajectory_scores_zero(tmp_path: Path) -> None:
    stamps, poses = _truth()
    rel = read_relations(_write(tmp_path / "r.txt", stamps, poses, [(0, 1), (3, 9), (20, 2)]))
    result = relation_errors(Trajectory.from_se2(stamps, poses), rel)
    assert result.used == 3 and result.missing == 0
    assert result.trans_mean_m < 1e-6 and result.rot_mean_deg < 1e-5


def test_known_errors_and_squared_statistics(tmp_path: Path) -> None:
    stamps, poses = _truth()
    pairs = [(k, k + 1) for k in range(10)]
    rel = read_relations(_write(tmp_path / "r.txt", stamps, poses, pairs))
    # The pose after scan 5 slides 0.1 m along its own x and turns 1 degree: relation (4, 5) sees that,
    # relation (5, 6) sees the inverse; every other relation is exact.
    est = list(poses)
    bump = SE2(0.1, 0.0, math.radians(1.0))
    est[5] = poses[5] @ bump
    result = relation_errors(Trajectory.from_se2(stamps, est), rel)
    t_err = np.sort(result.trans_errors_m)[-2:]
    assert np.allclose(result.rot_errors_deg[[4, 5]], 1.0, atol=1e-6)
    assert t_err[0] == pytest.approx(0.1, abs=0.01)
    assert result.trans_mean_m == pytest.approx(result.trans_errors_m.mean())
    assert result.rot_sq_mean_deg2 == pytest.approx(2.0 / 10.0, rel=1e-6)
    assert result.rot_std_deg == pytest.approx(np.std(result.rot_errors_deg))


def test_missing_stamps_are_counted_and_nothing_matching_raises(tmp_path: Path) -> None:
    stamps, poses = _truth()
    rel = read_relations(_write(tmp_path / "r.txt", stamps, poses, [(0, 1), (2, 3)]))
    short = Trajectory.from_se2(stamps[:2], poses[:2])
    result = relation_errors(short, rel)
    assert result.used == 1 and result.missing == 1
    far = read_relations(_write(tmp_path / "far.txt", stamps, poses, [(0, 1)], shift=1000.0))
    with pytest.raises(EvalError, match="matches the trajectory's stamps"):
        relation_errors(Trajectory.from_se2(stamps, poses), far)


def test_bad_relations_file_names_the_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 0 0 0 0 0 0\n1 2 3\n")
    with pytest.raises(EvalError, match=r"bad.txt:2"):
        read_relations(bad)
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    with pytest.raises(EvalError, match="no relations"):
        read_relations(empty)


def test_mit_csail_odometry_scores_the_published_figure(shared_data: Path) -> None:
    log = shared_data / "lidar2d" / "mit-csail" / "mit-csail.clf"
    relations = shared_data / "lidar2d" / "mit-csail" / "mit-csail.relations"
    if not (log.exists() and relations.exists()):
        pytest.skip(f"{log} or {relations} is absent")
    from lidarslam.io.registry import read_scans

    scans = read_scans(log)
    odom = Trajectory.from_se2([s.stamp for s in scans], [s.odom for s in scans if s.odom is not None])
    result = relation_errors(odom, read_relations(relations))
    assert result.missing == 0
    # README: raw odometry scores 1.68 m / 5.07 deg on mit-csail (Kümmerle et al. 2009).
    assert result.trans_mean_m == pytest.approx(1.68, abs=0.05)
    assert result.rot_mean_deg == pytest.approx(5.07, abs=0.1)
