import math

import numpy as np
import pytest

from lidarslam.errors import GeometryError
from lidarslam.geometry import SE2, umeyama


def test_compose_and_inverse_are_consistent() -> None:
    a = SE2(1.0, -2.0, 0.7)
    b = SE2(0.3, 0.4, -2.9)
    ab = a @ b
    np.testing.assert_allclose(ab.as_matrix(), a.as_matrix() @ b.as_matrix(), atol=1e-12)
    ident = a @ a.inverse()
    assert abs(ident.x) < 1e-12 and abs(ident.y) < 1e-12 and abs(ident.theta) < 1e-12
    assert a.between(ab).as_vector() == pytest.approx(b.as_vector())


def test_apply_matches_matrix() -> None:
    T = SE2(0.5, 1.5, math.pi / 3)
    pts = np.array([[1.0, 0.0], [0.0, 2.0], [-1.0, -1.0]])
    homog = np.column_stack((pts, np.ones(3))) @ T.as_matrix().T
    np.testing.assert_allclose(T.apply(pts), homog[:, :2], atol=1e-12)


def test_theta_is_wrapped() -> None:
    assert SE2(0, 0, 3 * math.pi).theta == pytest.approx(-math.pi)


def test_nonfinite_pose_is_rejected() -> None:
    with pytest.raises(GeometryError, match="finite"):
        SE2(float("nan"), 0.0, 0.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_umeyama_recovers_a_known_transform(dim: int) -> None:
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, dim))
    q, _ = np.linalg.qr(rng.normal(size=(dim, dim)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    t = rng.normal(size=dim)
    R, t_est, s = umeyama(src, src @ q.T + t)
    np.testing.assert_allclose(R, q, atol=1e-9)
    np.testing.assert_allclose(t_est, t, atol=1e-9)
    assert s == 1.0
