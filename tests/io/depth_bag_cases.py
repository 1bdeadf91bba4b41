"""Shared by the depth-bag tests: the bag kinds each roundtrip runs on, and one message of a bag edited."""

from __future__ import annotations

import dataclasses
from typing import Any

from lidarslam.io.rosbag.depth_writer import BagMessage

#: (bag name, ROS2 storage): a ROS1 .bag, a ROS2 sqlite3 folder, a ROS2 mcap folder
BAGS = [("bag.bag", "sqlite3"), ("bag2", "sqlite3"), ("bag2", "mcap")]


def edit_message(msgs: list[BagMessage], topic: str, index: int, **changes: Any) -> list[BagMessage]:
    """The messages with the ``index``-th one on ``topic`` given ``changes`` (fields of its message type)."""
    out, k = [], -1
    for tp, typ, t, m in msgs:
        if tp == topic:
            k += 1
            if k == index:
                m = dataclasses.replace(m, **changes)
        out.append((tp, typ, t, m))
    return out
