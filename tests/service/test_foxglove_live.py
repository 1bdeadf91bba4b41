"""The Foxglove WebSocket bridge: a protocol client connected to the live server receives a session's poses, map,
path and grid as the worker maps the uploaded scans (latency is measured in benchmarks/bench_foxglove_live.py)."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from conftest import LiveServer, lidar_session_body, sim_scans
from lidarslam.errors import ServiceError
from lidarslam.service.client import ServiceClient
from lidarslam.service.foxglove_live import FoxgloveLive
from lidarslam.service.foxglove_ws_client import FoxgloveWsClient


def test_a_client_receives_the_map_as_it_grows(live_server: LiveServer) -> None:
    bridge = FoxgloveLive(live_server.app.state.db, port=0, poll_s=0.02).start()
    sensor, scans = sim_scans(30)
    try:
        # connected before the session's channels exist: a channel created while a client connects can be
        # advertised to it before the server knows it has that client's subscription (foxglove-sdk 0.30)
        with ServiceClient(live_server.url, admin_token="admin-secret") as http, \
                FoxgloveWsClient(f"ws://127.0.0.1:{bridge.port}") as ws:
            body = lidar_session_body(sensor)
            sid = http.create_session(body.pop("kind"), **body)
            ws.wait_advertised(f"/sessions/{sid}/grid")  # a new session's channels, advertised within 1 s
            for i, scan in enumerate(scans):
                http.upload_scan(sid, i, scan.ranges, scan.stamp, odom=tuple(scan.odom.as_vector()))
            http.wait_processed(sid, len(scans), timeout_s=60)
            maps = ws.wait_for(f"/sessions/{sid}/map")
            tfs = ws.wait_for(f"/sessions/{sid}/tf", len(scans))
            grid = ws.decode(ws.wait_for(f"/sessions/{sid}/grid", timeout_s=5)[-1])
            path_message = ws.wait_for(f"/sessions/{sid}/path")[-1]
            path = ws.decode(path_message)
            cloud = ws.decode(maps[-1])
            last_tf = ws.decode(tfs[-1]).transforms[0]
        # a client that comes after the session finished gets its latest state as it subscribes
        with FoxgloveWsClient(f"ws://127.0.0.1:{bridge.port}") as late:
            late_map = late.decode(late.wait_for(f"/sessions/{sid}/map", timeout_s=5)[0])
            late_tf = late.wait_for(f"/sessions/{sid}/tf", timeout_s=5)[0]
            late.wait_for(f"/sessions/{sid}/grid", timeout_s=5)
    finally:
        bridge.stop()
    assert len(maps) >= 2  # the map grew in steps, one message per change
    assert late_map.data == cloud.data and late_tf.log_time_ns == tfs[-1].log_time_ns
    assert cloud.frame_id == f"{sid}/map" and cloud.point_stride == 12 and len(cloud.data) > 12 * 100
    # each message carries its frame's stamp; the last transform is the last scan's pose (close to the truth)
    assert tfs[-1].log_time_ns == round(scans[-1].stamp * 1e9)
    assert (last_tf.parent_frame_id, last_tf.child_frame_id) == (f"{sid}/map", f"{sid}/sensor")
    truth = scans[0].pose.inverse() @ scans[-1].pose
    assert np.hypot(last_tf.translation.x - truth.x, last_tf.translation.y - truth.y) < 0.1
    # the path goes out with each map change: every frame up to that change
    assert len(path.poses) == sum(m.log_time_ns <= path_message.log_time_ns for m in tfs) > 10
    cells = np.frombuffer(grid.data, np.int8)
    assert grid.column_count > 10 and (cells > 50).sum() > 50 and (cells == -1).any()


def test_a_busy_port_is_a_service_error(live_server: LiveServer) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        with pytest.raises(ServiceError, match=f"cannot listen on 127.0.0.1:{busy.getsockname()[1]}"):
            FoxgloveLive(live_server.app.state.db, port=busy.getsockname()[1]).start()


def test_the_live_map_holds_one_point_per_voxel() -> None:
    from lidarslam.service.foxglove_live import _Feed

    feed = _Feed("s", "depth", voxel_m=0.1)
    feed.pending = [np.array([[0.01, 0.01, 0.01], [0.02, 0.03, 0.04], [0.55, 0.0, 0.0]])]
    first = FoxgloveLive._map_points(feed).copy()
    assert len(first) == 2 and np.allclose(first[0], [0.01, 0.01, 0.01], atol=1e-6)
    feed.pending = [np.array([[0.05, 0.05, 0.05], [1.0, 1.0, 1.0]])]  # one voxel held already, one new
    second = FoxgloveLive._map_points(feed)
    assert len(second) == 3 and np.allclose(second[:2], first) and np.allclose(second[2], [1.0, 1.0, 1.0])
