"""The library side of ``lidarslam replay``: which frames a plan sends (every N-th, the first N), and their
uploads sent in order at the rate asked for."""

from __future__ import annotations

from typing import Any

import numpy as np

from conftest import sim_scans
from lidarslam.service.captures import LoadedCapture
from lidarslam.service.replay_stream import ReplayOptions, plan_replay, send_frames


class Recorder:
    """A ServiceClient stand-in that keeps what it was sent."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, Any]] = []

    def send(self, sid: str, frame: Any) -> dict[str, Any]:
        self.sent.append((sid, frame))
        return {"seq": frame.seq}


def capture() -> LoadedCapture:
    sensor, scans = sim_scans(10)
    params = {"angles": np.asarray(sensor.angles).tolist(), "range_min": sensor.range_min}
    return LoadedCapture("lidar2d", scans, params, None, "sim")


def test_a_plan_sends_every_nth_frame_up_to_the_limit() -> None:
    loaded = capture()
    plan = plan_replay(loaded, ReplayOptions(every=3, limit=3))
    assert plan.kind == "lidar2d" and plan.count == 3 and plan.chunker is None
    assert [f.stamp for f in plan.frames] == [loaded.frames[i].stamp for i in (0, 3, 6, 9)]
    assert plan.span_s() == loaded.frames[6].stamp - loaded.frames[0].stamp
    whole = plan_replay(loaded, ReplayOptions())
    assert whole.count == 10 and whole.frames is loaded.frames


def test_frames_are_sent_in_order_as_their_uploads() -> None:
    loaded = capture()
    plan = plan_replay(loaded, ReplayOptions(limit=4))
    client, progress = Recorder(), []
    stats = send_frames(client, "sid", plan, 0.0, lambda done, _s: progress.append(done))  # type: ignore[arg-type]
    assert progress == [1, 2, 3, 4] and len(stats.latencies_ms) == 4 and stats.imu_samples == 0
    for seq, (sid, up) in enumerate(client.sent):
        assert sid == "sid" and up.seq == seq and up.angles is None  # the session has the beam angles
        np.testing.assert_array_equal(up.ranges, np.asarray(loaded.frames[seq].ranges, np.float32))
