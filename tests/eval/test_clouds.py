"""The seed's cloud metrics on clouds with known distances."""

from __future__ import annotations

import numpy as np
import pytest

from lidarslam.errors import EvalError
from lidarslam.eval.clouds import cloud_metrics, consecutive_cloud_metrics


def grid(n: int = 20, spacing: float = 0.01) -> np.ndarray:
    u, v = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    return np.column_stack([u.ravel(), v.ravel(), np.zeros(n * n)])


def test_a_shifted_plane_gives_the_shift_everywhere() -> None:
    a = grid()
    m = cloud_metrics(a + np.array([0.0, 0.0, 0.02]), a)
    assert m.mean_cm == pytest.approx(2.0)
    assert m.mse_cm2 == pytest.approx(4.0)
    assert m.hausdorff_m == pytest.approx(0.02)
    assert m.overlap_fraction == 1.0 and m.overlap_rmse_cm == pytest.approx(2.0)


def test_unseen_points_count_in_the_seed_figures_but_not_in_the_overlap() -> None:
    a = grid()
    far = np.array([[0.0, 0.0, 0.8]])
    m = cloud_metrics(np.vstack([a, far]), a)
    assert m.hausdorff_m == pytest.approx(0.8)
    assert m.mean_cm == pytest.approx(80.0 / 401)
    assert m.overlap_fraction == pytest.approx(400 / 401)
    assert m.overlap_mean_cm == pytest.approx(0.0)


def test_consecutive_metrics_average_the_pairs() -> None:
    a = grid()
    m = consecutive_cloud_metrics([a, a + np.array([0, 0, 0.01]), a + np.array([0, 0, 0.04])])
    assert m.pairs == 2
    assert m.mean_cm == pytest.approx((1.0 + 3.0) / 2)
    with pytest.raises(EvalError):
        consecutive_cloud_metrics([a])
    with pytest.raises(EvalError):
        cloud_metrics(np.zeros((0, 3)), a)
