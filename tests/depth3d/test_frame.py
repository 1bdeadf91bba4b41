"""DepthFrame: back-projection against the pinhole model, filtering, and clear errors on bad input."""

from __future__ import annotations

import numpy as np
import pytest

from lidarslam.errors import DepthError
from lidarslam.types.depth import DepthFrame, scale_intrinsics

K = np.array([[100.0, 0.0, 32.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]])


def test_points_follow_the_pinhole_model() -> None:
    depth = np.full((48, 64), 2.0, np.float32)
    pts = DepthFrame(depth, K, 0.0).points()
    assert pts.shape == (48 * 64, 3)
    # pixel (row 10, col 20) -> x = (20 - 32) * 2 / 100, y = (10 - 24) * 2 / 100
    np.testing.assert_allclose(pts[10 * 64 + 20], [-0.24, -0.28, 2.0], atol=1e-9)
    u = pts[:, 0] * 100.0 / pts[:, 2] + 32.0
    np.testing.assert_allclose(u.reshape(48, 64)[0], np.arange(64), atol=1e-9)


def test_filters_drop_invalid_low_confidence_and_out_of_range_pixels() -> None:
    depth = np.full((48, 64), 2.0, np.float32)
    depth[0, 0] = np.nan
    depth[0, 1] = 0.0
    depth[0, 2] = 9.0
    depth[0, 3] = np.inf
    conf = np.full((48, 64), 2, np.uint8)
    conf[1, :] = 0
    f = DepthFrame(depth, K, 0.0, confidence=conf)
    assert len(f.points(max_depth_m=5.0)) == 48 * 64 - 4
    assert len(f.points(max_depth_m=5.0, min_confidence=1)) == 48 * 64 - 4 - 64
    strided = f.points(stride=2, max_depth_m=5.0)
    assert len(strided) == 24 * 32 - 2  # (0,0) NaN and (0,2) too far sit on the stride grid
    assert np.all(strided[:, 2] == 2.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"depth": np.zeros((48, 64), np.uint16)}, "float metres"),
        ({"depth": np.zeros(64, np.float32)}, "2D image"),
        ({"K": np.array([[100.0, 0, 500.0], [0, 100.0, 24.0], [0, 0, 1]])}, "do not fit"),
        ({"K": scale_intrinsics(K, 10.0, 10.0)}, "do not fit"),
        ({"confidence": np.zeros((10, 10), np.uint8)}, "confidence shape"),
        ({"T_world_camera": np.full((4, 4), np.nan)}, "T_world_camera"),
    ],
)
def test_bad_frames_raise_depth_error_naming_the_frame(kwargs: dict, message: str) -> None:
    args = {"depth": np.ones((48, 64), np.float32), "K": K, "stamp": 0.0, "index": 7}
    args.update(kwargs)
    with pytest.raises(DepthError, match=message) as err:
        DepthFrame(**args)
    assert "frame 7" in str(err.value)


def test_scale_intrinsics_maps_colour_to_depth_resolution() -> None:
    K_color = np.array([[1352.0, 0.0, 962.0], [0.0, 1352.0, 722.0], [0.0, 0.0, 1.0]])
    Kd = scale_intrinsics(K_color, 256 / 1920, 192 / 1440)
    np.testing.assert_allclose(Kd[0], [1352 * 256 / 1920, 0.0, 962 * 256 / 1920])
    np.testing.assert_allclose(Kd[2], [0.0, 0.0, 1.0])


def test_precomputed_rays_give_the_same_points() -> None:
    from lidarslam.types.depth import ray_directions

    rng = np.random.default_rng(3)
    depth = rng.uniform(0.2, 6.0, (48, 64)).astype(np.float32)
    depth[5, 7] = np.nan
    conf = rng.integers(0, 3, (48, 64)).astype(np.uint8)
    f = DepthFrame(depth, K, 0.0, confidence=conf)
    for stride in (1, 2, 3):
        kw = {"min_confidence": 1, "max_depth_m": 4.0, "stride": stride}
        rays = ray_directions(K, f.shape, stride)
        np.testing.assert_allclose(f.points(rays=rays, **kw), f.points(**kw), rtol=1e-12, atol=1e-12)
    with pytest.raises(DepthError, match="rays of shape"):
        f.points(rays=ray_directions(K, f.shape, 2), stride=1)
