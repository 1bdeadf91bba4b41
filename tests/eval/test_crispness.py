"""Map crispness on synthetic planes: a single wall is thin, a doubled or smeared one is not."""

from __future__ import annotations

import numpy as np
import pytest

from lidarslam.errors import EvalError
from lidarslam.eval.crispness import map_crispness, plane_residuals


def wall(n: int = 20000, noise_m: float = 0.003, seed: int = 0) -> np.ndarray:
    """A 2 x 2 m wall in the z = 0 plane with Gaussian depth noise."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0.0, 2.0, (n, 2))
    return np.column_stack([u, rng.normal(0.0, noise_m, n)])


def test_a_single_wall_spreads_as_its_noise() -> None:
    c = map_crispness(wall(noise_m=0.003))
    assert c.spread_p50_cm == pytest.approx(0.3, abs=0.05)
    assert c.thickness_p50_cm == pytest.approx(2 * 1.645 * 0.3, abs=0.15)  # the 5-95 % range of a Gaussian
    assert c.thick_fraction == 0.0 and c.neighbourhoods > 300


def test_a_doubled_wall_is_told_from_a_single_one() -> None:
    single = map_crispness(wall())
    doubled = wall()
    doubled[::2, 2] += 0.07  # half the points 7 cm off: the same wall seen from two poses
    double = map_crispness(doubled)
    # two strands: up to half the gap about the mid-plane (the nearest 96 points favour the centre's own strand)
    assert 2.5 < double.spread_p50_cm <= 3.6
    assert double.spread_p50_cm > 5 * single.spread_p50_cm
    assert double.thick_fraction > 0.95 and single.thick_fraction == 0.0


def test_the_metric_ignores_the_frame_and_grows_with_the_smear() -> None:
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    pts = wall()
    turned = map_crispness(pts @ Q.T + np.array([5.0, -2.0, 1.0]))
    assert turned.spread_p50_cm == pytest.approx(map_crispness(pts).spread_p50_cm, abs=0.02)
    spreads = [map_crispness(wall(noise_m=s)).spread_p50_cm for s in (0.002, 0.005, 0.01)]
    assert spreads == sorted(spreads)


def test_a_room_corner_of_two_walls_keeps_most_neighbourhoods_thin() -> None:
    a = wall(10000)
    b = wall(10000, seed=1)[:, [2, 1, 0]]  # the x = 0 wall, meeting the first along the y axis
    c = map_crispness(np.vstack([a, b]))
    assert c.spread_p50_cm < 0.5 and c.thick_fraction < 0.15


def test_plane_residuals_skip_the_padding() -> None:
    nb = np.zeros((1, 4, 3))
    nb[0, :3] = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
    nb[0, 3] = [np.inf, np.inf, np.inf]
    eig, dist = plane_residuals(nb, np.array([[True, True, True, False]]))
    assert eig[0, 0] == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(dist[0, 3]) and np.allclose(dist[0, :3], 0.0)


def test_too_few_points_or_no_surface_is_an_eval_error() -> None:
    with pytest.raises(EvalError, match="at least"):
        map_crispness(np.zeros((3, 3)))
    with pytest.raises(EvalError, match="looks like a surface"):
        line = np.column_stack([np.linspace(0, 2, 500), np.zeros(500), np.zeros(500)])
        map_crispness(line)
    with pytest.raises(EvalError, match=r"\(N, 3\)"):
        map_crispness(np.zeros((5, 2)))
