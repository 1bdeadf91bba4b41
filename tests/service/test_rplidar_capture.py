"""``lidarslam capture rplidar`` against a pseudo-terminal speaking the RPLIDAR serial protocol."""

from __future__ import annotations

import numpy as np
import pytest

from lidarslam.service.client import ServiceClient
from lidarslam.service.rplidar_capture import open_lidar, stream_rplidar, turn_to_scan
from lidarslam.service.rplidar_emulator import RplidarEmulator, encode_node, simulated_turns


def test_node_encoding_matches_the_library() -> None:
    from rplidar import _process_scan

    new_scan, quality, angle, distance = _process_scan(encode_node(True, 47, 123.456, 2345.5))
    assert new_scan and quality == 47
    assert angle == pytest.approx(123.456, abs=1 / 64) and distance == pytest.approx(2345.5, abs=0.25)


def test_turn_to_scan_converts_clockwise_degrees() -> None:
    ranges, angles = turn_to_scan([(47, 90.0, 1000.0), (47, 0.0, 2000.0), (47, 270.0, 500.0)])
    # 90 deg clockwise = -pi/2 counter-clockwise; sorted by angle.
    np.testing.assert_allclose(angles, [-np.pi / 2, 0.0, np.pi / 2], atol=1e-6)
    np.testing.assert_allclose(ranges, [1.0, 2.0, 0.5])


def test_info_and_health_over_a_pty() -> None:
    with RplidarEmulator(simulated_turns()) as emu:
        lidar = open_lidar(emu.port)
        try:
            info = lidar.get_info()
            assert info["model"] == 0x28 and info["firmware"] == (0x01, 0x18)
            assert lidar.get_health() == ("Good", 0)
        finally:
            lidar.disconnect()


def test_capture_streams_turns_to_the_service(live_server: object) -> None:
    url = live_server.url  # type: ignore[attr-defined]
    truth = simulated_turns(seed=5)
    with RplidarEmulator(truth, rate_hz=50.0) as emu, ServiceClient(url) as client:
        sid, sent = stream_rplidar(emu.port, client, max_scans=6)
        assert sent == 6 and emu.turns_sent >= 6
        status = client.wait_processed(sid, 6, timeout_s=60)
    assert status["frames_received"] == 6 and status["errors"] == 0
    assert status["params"]["range_max"] == 12.0
    assert 0x20 in emu.commands and 0x52 in emu.commands  # SCAN and GET_HEALTH were sent
    # The first stored scan is the emulator's first turn: valid returns, angles CCW, metres (to 1/4 mm).
    from sqlalchemy import select

    from lidarslam.service.codec import decode_scan
    from lidarslam.service.models import FrameRow

    with live_server.app.state.db.read() as s:  # type: ignore[attr-defined]
        payload = s.scalar(select(FrameRow.payload).where(FrameRow.session_id == sid, FrameRow.seq == 0))
    got = decode_scan(payload)
    angles, ranges = simulated_turns(seed=5)(0)
    ok = np.isfinite(ranges) & (ranges > 0)
    want_a = (np.asarray(angles)[ok] + np.pi) % (2 * np.pi) - np.pi
    order = np.argsort(want_a)
    assert got.angles is not None and got.ranges.size == ok.sum()
    np.testing.assert_allclose(got.ranges, np.asarray(ranges)[ok][order], atol=1e-3)
    np.testing.assert_allclose(got.angles, want_a[order], atol=np.deg2rad(1 / 64) + 1e-6)
