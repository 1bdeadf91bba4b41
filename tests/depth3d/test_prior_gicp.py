"""GICP with the motion prior inside: exact recovery on a well-constrained scene, the prior in a free direction."""

from __future__ import annotations

from typing import Any

import numpy as np
import small_gicp

from lidarslam.depth3d.motion import se3_exp, se3_log
from lidarslam.depth3d.prior_gicp import GaussianSource, gaussian_source, refine_with_prior, target_points
from lidarslam.geometry.se3 import se3_inverse, transform_points_3d


def _grid(n: int, size: float) -> np.ndarray:
    u = np.linspace(-size / 2, size / 2, n)
    a, b = np.meshgrid(u, u)
    return np.stack([a.ravel(), b.ravel()], axis=1)


def _corner() -> np.ndarray:
    """Three orthogonal 1.2 m walls (floor and two walls): every direction constrained."""
    g = _grid(40, 1.2)
    z = np.zeros(len(g))
    return np.vstack([np.c_[g[:, 0], g[:, 1], z + 2.0], np.c_[g[:, 0], z + 0.6, g[:, 1] + 2.0],
                      np.c_[z - 0.6, g[:, 0], g[:, 1] + 2.0]])


def _clouds(scene: np.ndarray, T_target_source: np.ndarray) -> tuple[np.ndarray, Any, GaussianSource]:
    t_cloud, t_tree = small_gicp.preprocess_points(scene, downsampling_resolution=0.03, num_neighbors=10)
    source_pts = transform_points_3d(se3_inverse(T_target_source), scene)
    s_cloud, _ = small_gicp.preprocess_points(source_pts, downsampling_resolution=0.04, num_neighbors=10)
    return target_points(t_cloud), t_tree, gaussian_source(s_cloud)


def test_without_prior_the_true_pose_is_recovered_from_a_perturbed_start() -> None:
    T_true = se3_exp(np.array([0.02, -0.03, 0.01, 0.05, -0.02, 0.03]))
    target, tree, source = _clouds(_corner(), T_true)
    T0 = T_true @ se3_exp(np.array([0.01, 0.0, -0.01, 0.02, 0.01, -0.015]))
    T = refine_with_prior(target, tree, source, T0, np.eye(4), np.zeros((6, 6)), max_correspondence_m=0.1,
                          iterations=15)
    err = se3_log(se3_inverse(T_true) @ T)
    assert np.degrees(np.linalg.norm(err[:3])) < 0.05
    assert np.linalg.norm(err[3:]) < 1e-3


def test_a_free_direction_follows_the_prior_and_a_constrained_one_the_data() -> None:
    g = _grid(50, 1.5)
    wall = np.c_[g[:, 0], g[:, 1], np.full(len(g), 2.0)]  # one plane facing the camera: x, y translation free
    T_true = np.eye(4)
    target, tree, source = _clouds(wall, T_true)
    T_prior = se3_exp(np.array([0.0, 0.0, 0.0, 0.03, -0.02, 0.02]))  # off by 3 / 2 cm in-plane, 2 cm in depth
    P = np.diag([1e8] * 3 + [1e4] * 3)
    T = refine_with_prior(target, tree, source, np.eye(4), T_prior, P, max_correspondence_m=0.1, iterations=10)
    t = T[:3, 3]
    np.testing.assert_allclose(t[:2], [0.03, -0.02], atol=2e-3)  # the wall says nothing about x, y
    assert abs(t[2]) < 0.1 * 0.02  # its depth pins z far more than the prior does


def test_the_same_input_gives_bitwise_the_same_pose() -> None:
    T_true = se3_exp(np.array([0.01, 0.02, -0.01, 0.03, 0.0, -0.02]))
    target, tree, source = _clouds(_corner(), T_true)
    P = np.diag([1e6] * 3 + [1e5] * 3)
    a = refine_with_prior(target, tree, source, np.eye(4), T_true, P, max_correspondence_m=0.1, iterations=5)
    b = refine_with_prior(target, tree, source, np.eye(4), T_true, P, max_correspondence_m=0.1, iterations=5)
    np.testing.assert_array_equal(a, b)
