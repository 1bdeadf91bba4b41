"""A client of the event stream's live map, in Python: parses the SSE text and applies ``mapdelta`` events the
way the viewer does (a full one replaces the map and the path), so tests can compare it with the pipeline."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lidarslam.service.live_map import unb64


def sse_events(text: str) -> list[tuple[str, dict[str, Any]]]:
    """(event name, JSON data) of every event in an SSE body."""
    out = []
    for block in text.split("\n\n"):
        name, data = "message", ""
        for line in block.split("\n"):
            if line.startswith("event: "):
                name = line[7:]
            elif line.startswith("data: "):
                data += line[6:]
        if data:
            out.append((name, json.loads(data)))
    return out


@dataclass
class LiveMap:
    points: list[np.ndarray] = field(default_factory=list)
    scans: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    corrected: dict[int, np.ndarray] = field(default_factory=dict)
    seqs_covered: list[tuple[int, int]] = field(default_factory=list)
    fulls: int = 0
    grid: dict[str, float] | None = None

    def apply(self, msg: dict[str, Any]) -> None:
        if msg["full"]:
            self.points, self.scans, self.fulls = [], [], self.fulls + 1
            xyz = unb64(msg["path"], 3)
            self.corrected = {s: xyz[i] for i, s in enumerate(msg["path_seqs"])}
        self.grid = msg.get("grid", self.grid)
        self.points.append(unb64(msg["points"], 3))
        self.scans += [(np.asarray(s["origin"]), unb64(s["ends"], 2)) for s in msg.get("scans", [])]
        self.seqs_covered.append((msg["first_seq"], msg["seq"]))

    def cloud(self) -> np.ndarray:
        return np.vstack(self.points) if self.points else np.zeros((0, 3), np.float32)


def replay(text: str) -> tuple[LiveMap, list[dict[str, Any]]]:
    """The live map and the pose events of an event-stream body."""
    live, poses = LiveMap(), []
    for name, msg in sse_events(text):
        if name == "mapdelta":
            live.apply(msg)
        elif name == "pose":
            poses.append(msg)
    return live, poses
