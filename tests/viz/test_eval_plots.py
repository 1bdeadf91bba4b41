"""The evaluation figures: which axes, which positions and which relations they draw."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lidarslam.errors import EvalError
from lidarslam.eval.relations import Relations, relation_errors
from lidarslam.eval.trajectory import ate, rpe
from lidarslam.geometry import SE2, matrix_from_quaternion
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.viz.eval_plots import ate_aligned_positions, plot_ate, plot_relations, plot_rpe, top_view_axes


def _wall_trajectory(n: int = 60) -> Trajectory:
    """A camera sweeping a wall: large spread in x and z, little in y."""
    t = np.linspace(0.0, 6.0, n)
    poses = np.tile(np.eye(4), (n, 1, 1))
    for k, tk in enumerate(t):
        poses[k] = matrix_from_quaternion([2.0 * np.cos(tk), 0.05 * np.sin(3 * tk), 1.5 * np.sin(tk)], [0, 0, 0, 1])
    return Trajectory(t, poses)


def test_top_view_takes_the_two_axes_of_largest_spread() -> None:
    pts = _wall_trajectory().positions
    assert top_view_axes(pts, planar=False) == (0, 2)
    assert top_view_axes(pts, planar=True) == (0, 1)
    assert top_view_axes(pts[:, [2, 1, 0]] * [1.0, 10.0, 0.01], planar=False) == (0, 1)


def test_aligned_positions_lie_on_the_reference_for_a_rigid_copy() -> None:
    ref = _wall_trajectory()
    T = matrix_from_quaternion([1.0, -2.0, 0.5], [0.1, 0.2, 0.3, 0.9])
    est = ref.transformed(T)
    result = ate(est, ref, alignment="se3")
    stamps, aligned, ref_xyz = ate_aligned_positions(est, ref, result, max_dt_s=0.02)
    assert np.allclose(stamps, ref.stamps) and np.allclose(aligned, ref.positions, atol=1e-9)
    assert np.allclose(ref_xyz, ref.positions)


def test_a_result_from_another_association_is_refused(tmp_path: Path) -> None:
    ref = _wall_trajectory()
    est = Trajectory(ref.stamps + 0.03, ref.poses)  # 30 ms late: pairs within 50 ms, none within 20 ms
    result = ate(est, ref, alignment="se3", max_dt_s=0.05)
    with pytest.raises(EvalError, match="no stamps agree"):
        plot_ate(tmp_path / "a.png", est, ref, result, max_dt_s=0.02)
    other = ate(ref.subset(np.arange(30)), ref, alignment="se3")
    with pytest.raises(EvalError, match="not those of the"):
        plot_ate(tmp_path / "a.png", est, ref, other, max_dt_s=0.05)


def test_ate_figure_is_written(tmp_path: Path) -> None:
    ref = _wall_trajectory()
    noisy = ref.poses.copy()
    noisy[:, :3, 3] += np.random.default_rng(1).normal(0.0, 0.02, (len(ref), 3))
    est = Trajectory(ref.stamps, noisy)
    plot_ate(tmp_path / "ate.png", est, ref, ate(est, ref, alignment="se3"), max_dt_s=0.02)
    with Image.open(tmp_path / "ate.png") as img:
        assert img.size == (1080, 1200)


def test_relation_figure_uses_the_t1_of_the_used_relations(tmp_path: Path) -> None:
    stamps = np.arange(20.0)
    poses = [SE2(0.5 * k, 0.0, 0.0) for k in range(20)]
    t1 = np.array([0.0, 3.0, 50.0, 7.0])
    rel = Relations(t1, t1 + 2.0, [SE2(1.0, 0.0, 0.0)] * 4)
    result = relation_errors(Trajectory.from_se2(stamps, poses), rel)
    assert result.used_index.tolist() == [0, 1, 3] and result.missing == 1
    assert rel.t1[result.used_index].tolist() == [0.0, 3.0, 7.0]
    plot_relations(tmp_path / "rel.png", rel, result)
    with Image.open(tmp_path / "rel.png") as img:
        assert img.size == (1440, 840)


def test_rpe_figure_is_written_for_every_unit(tmp_path: Path) -> None:
    ref = _wall_trajectory()
    noisy = ref.poses.copy()
    noisy[:, :3, 3] += np.random.default_rng(2).normal(0.0, 0.01, (len(ref), 3))
    est = Trajectory(ref.stamps, noisy)
    for unit, delta in (("frames", 1), ("s", 0.5), ("m", 1.0)):
        plot_rpe(tmp_path / f"rpe_{unit}.png", est, rpe(est, ref, delta=delta, unit=unit))  # type: ignore[arg-type]
        with Image.open(tmp_path / f"rpe_{unit}.png") as img:
            assert img.size == (1440, 840)
