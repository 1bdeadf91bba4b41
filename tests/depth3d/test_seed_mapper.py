"""SeedMapper3D, the seed replica: chosen by the config's mode, pickled mid-run it continues to the identical result,
and a checkpoint of a seed-mode Mapper3D from before it had its own class loads as one."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from lidarslam.depth3d.config import MapperConfig, for_backend
from lidarslam.depth3d.mapper import Mapper3D, make_mapper
from lidarslam.depth3d.seed import SeedMapper3D
from lidarslam.errors import ConfigError
from lidarslam.sim.depth_camera import synthetic_frames
from lidarslam.types.depth import DepthFrame

SEED = for_backend("seed")


@pytest.fixture(scope="module")
def frames() -> list[DepthFrame]:
    return synthetic_frames(8, shape=(48, 64), noise_m=0.002, seed=3)


def test_the_config_mode_picks_the_mapper() -> None:
    assert type(make_mapper(SEED)) is SeedMapper3D
    assert type(make_mapper(MapperConfig())) is Mapper3D
    assert type(make_mapper()) is Mapper3D
    with pytest.raises(ConfigError, match="SeedMapper3D"):
        Mapper3D(SEED)
    with pytest.raises(ConfigError, match="mode 'seed'"):
        SeedMapper3D(MapperConfig())


def test_a_pickled_seed_mapper_continues_to_the_identical_result(frames: list[DepthFrame]) -> None:
    straight = make_mapper(SEED)
    for f in frames:
        straight.add_frame(f)
    half = make_mapper(SEED)
    for f in frames[:4]:
        half.add_frame(f)
    resumed = pickle.loads(pickle.dumps(half))
    for f in frames[4:]:
        resumed.add_frame(f)
    np.testing.assert_array_equal(resumed.trajectory().poses, straight.trajectory().poses)
    np.testing.assert_array_equal(resumed.map_points(), straight.map_points())
    assert resumed.stats() == straight.stats()


def test_a_seed_mode_mapper3d_checkpoint_loads_as_the_seed_mapper(frames: list[DepthFrame]) -> None:
    straight = make_mapper(SEED)
    for f in frames:
        straight.add_frame(f)
    half = make_mapper(SEED)
    for f in frames[:4]:
        half.add_frame(f)
    # what Mapper3D.__getstate__ gave in mode "seed": the default mode's fields beside the seed's
    old = {**vars(Mapper3D(MapperConfig())), **vars(half), "_native": None}
    loaded = Mapper3D.__new__(Mapper3D)
    loaded.__setstate__(old)
    assert type(loaded) is SeedMapper3D
    assert "anchors" not in vars(loaded)
    for f in frames[4:]:
        loaded.add_frame(f)
    np.testing.assert_array_equal(loaded.trajectory().poses, straight.trajectory().poses)
    np.testing.assert_array_equal(loaded.map_points(), straight.map_points())
