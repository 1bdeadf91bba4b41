import numpy as np
import pytest

from lidarslam.errors import ReaderError
from lidarslam.geometry import matrix_from_quaternion
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.io.tum import read_tum, write_tum


def test_tum_roundtrip(tmp_path) -> None:
    poses = np.stack([matrix_from_quaternion([i, 2 * i, -i], [0.1 * i, 0.2, 0.3, 1.0]) for i in range(5)])
    traj = Trajectory(np.arange(5) * 0.1 + 1000.0, poses)
    path = tmp_path / "t.tum"
    write_tum(path, traj)
    back = read_tum(path)
    np.testing.assert_allclose(back.stamps, traj.stamps, atol=1e-6)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-6)


def test_bad_line_is_named(tmp_path) -> None:
    path = tmp_path / "bad.tum"
    path.write_text("# comment\n0.0 0 0 0 0 0 0 1\n0.1 0 0 x 0 0 0 1\n")
    with pytest.raises(ReaderError, match=r"bad.tum:3: non-numeric"):
        read_tum(path)


def test_decreasing_stamps_are_refused(tmp_path) -> None:
    path = tmp_path / "back.tum"
    path.write_text("1.0 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n")
    with pytest.raises(ReaderError, match="does not increase"):
        read_tum(path)
