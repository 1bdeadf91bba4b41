"""400-digit integers (issue 14, item 7): ``float(int)`` raised OverflowError in the checks of ``stamp``, ``odom``,
depth ``meta`` (``stamp``, ``depth_scale``, ``pose``, ``intrinsics``) and config values: a 500 in plain text and
the connection dropped. Each is now a 4xx JSON error naming the field. Against a real server on loopback.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from reliability_helpers import auth, lidar_session_body, sim_scans, start_server

BIG = 10**400
W, H = 64, 48
INTR = {"fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    tmp = tmp_path_factory.mktemp("bigint")
    srv = start_server(f"sqlite:///{tmp / 'bigint.db'}", tmp)
    try:
        yield srv
    finally:
        srv.stop()


def depth_png() -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.full((H, W), 1000, np.uint16)).save(buf, "PNG")
    return buf.getvalue()


def refused_naming(res: httpx.Response, field: str, label: str) -> None:
    assert 400 <= res.status_code < 500, (label, res.status_code, res.text[:300])
    assert res.headers["content-type"].startswith("application/json"), (label, res.text[:300])
    body = res.json()
    assert body.get("field") == field or field in body["error"], (label, body)


def test_huge_integers_are_4xx_json_naming_the_field(server: Any) -> None:
    sensor, scans = sim_scans(1)
    good = {"seq": 0, "stamp": 0.0, "ranges": [float(r) if np.isfinite(r) else None for r in scans[0].ranges]}
    meta = {"seq": 0, "stamp": 0.0, "depth_scale": 0.001, "intrinsics": INTR}
    png = depth_png()
    with httpx.Client(base_url=server.url, timeout=30) as http:
        lidar = http.post("/api/v1/sessions", json=lidar_session_body(sensor)).json()
        depth = http.post("/api/v1/sessions", json={"kind": "depth", "width": W, "height": H}).json()
        frames = f"/api/v1/sessions/{lidar['id']}/frames"
        for label, body, field in [
            ("stamp", {**good, "stamp": BIG}, "stamp"),
            ("odom", {**good, "odom": [BIG, 0, 0]}, "odom.x"),
            ("odom theta", {**good, "odom": [0, 0, -BIG]}, "odom.theta"),
        ]:
            refused_naming(http.post(frames, json=body, headers=auth(lidar["token"])), field, label)
        dframes = f"/api/v1/sessions/{depth['id']}/frames"
        for label, m, field in [
            ("meta stamp", {**meta, "stamp": BIG}, "stamp"),
            ("meta depth_scale", {**meta, "depth_scale": BIG}, "depth_scale"),
            ("meta pose", {**meta, "pose": [BIG] + [0] * 15}, "pose"),
            ("meta intrinsics", {**meta, "intrinsics": {**INTR, "fx": BIG}}, "intrinsics.fx"),
        ]:
            files = {"meta": (None, json.dumps(m)), "depth": ("d.png", png, "image/png")}
            refused_naming(http.post(dframes, files=files, headers=auth(depth["token"])), field, label)
        for label, body, field in [
            ("config float", {**lidar_session_body(sensor), "config": {"grid": {"resolution_m": BIG}}},
             "config.grid.resolution_m"),
            ("config int", {**lidar_session_body(sensor), "config": {"frontend": {"icp_iterations": -BIG}}},
             "config.frontend.icp_iterations"),
            ("rate_hz", {**lidar_session_body(sensor), "rate_hz": BIG}, "rate_hz"),
            ("T_base_laser", {**lidar_session_body(sensor), "T_base_laser": [BIG, 0, 0]}, "T_base_laser"),
            ("session intrinsics", {"kind": "depth", "intrinsics": {**INTR, "cx": BIG}}, "intrinsics"),
        ]:
            refused_naming(http.post("/api/v1/sessions", json=body), field, label)
        skip = http.post(f"/api/v1/sessions/{lidar['id']}/skip", json={"seq": BIG}, headers=auth(lidar["token"]))
        refused_naming(skip, "seq", "skip seq")
        # and the same session still takes a sound frame
        ok = http.post(frames, json=good, headers=auth(lidar["token"]))
        assert ok.status_code == 200, ok.text[:300]
