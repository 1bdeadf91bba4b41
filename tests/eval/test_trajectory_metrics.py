import numpy as np
import pytest

from lidarslam.errors import EvalError
from lidarslam.eval.trajectory import ate, end_drift_m, rpe
from lidarslam.geometry import SE2, matrix_from_quaternion
from lidarslam.geometry.trajectory import Trajectory


def _helix(n: int = 50) -> Trajectory:
    t = np.linspace(0, 5, n)
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i, ti in enumerate(t):
        yaw = 0.3 * ti
        poses[i] = matrix_from_quaternion([np.cos(ti), np.sin(ti), 0.1 * ti], [0, 0, np.sin(yaw / 2), np.cos(yaw / 2)])
    return Trajectory(t, poses)


def test_ate_is_zero_for_a_rigidly_moved_copy() -> None:
    ref = _helix()
    T = matrix_from_quaternion([1.0, -2.0, 0.5], [0.1, 0.2, 0.3, 0.9])
    result = ate(ref.transformed(T), ref)
    assert result.rmse_m < 1e-9
    assert result.pairs == len(ref)


def test_ate_without_alignment_sees_the_offset() -> None:
    ref = _helix()
    T = np.eye(4)
    T[0, 3] = 0.25
    assert ate(ref.transformed(T), ref, alignment="none").rmse_m == pytest.approx(0.25)


def test_se2_alignment_on_planar_trajectories() -> None:
    poses = [SE2(0.1 * i, 0.02 * i * i, 0.05 * i) for i in range(20)]
    ref = Trajectory.from_se2(np.arange(20.0), poses)
    moved = Trajectory.from_se2(np.arange(20.0), [SE2(3.0, 1.0, 0.4) @ p for p in poses])
    assert ate(moved, ref, alignment="se2").rmse_m < 1e-9
    assert ref.is_planar


def test_rpe_and_drift_measure_a_scale_error() -> None:
    ref = _helix()
    scaled = Trajectory(ref.stamps, ref.poses.copy())
    scaled.poses[:, :3, 3] *= 1.1
    assert rpe(scaled, ref).trans_mean_m > 0
    assert end_drift_m(scaled, ref) == pytest.approx(0.1 * np.linalg.norm(ref.poses[-1, :3, 3] - ref.poses[0, :3, 3]))


def test_stamps_that_match_nothing_are_an_error() -> None:
    ref = _helix()
    late = Trajectory(ref.stamps + 100.0, ref.poses)
    with pytest.raises(EvalError, match="no stamps agree"):
        ate(late, ref)
