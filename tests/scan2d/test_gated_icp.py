"""The loop ICP and PL-ICP share (scan2d/_gated_icp.py): the gate shrinks only once settled, converges at the
smallest gate, stops when correspondences run out."""

from __future__ import annotations

from lidarslam.geometry import SE2
from lidarslam.scan2d._gated_icp import iterate_with_shrinking_gate, too_few_correspondences
from lidarslam.scan2d.icp import IcpConfig


def test_the_gate_shrinks_once_settled_and_converges_at_the_smallest() -> None:
    cfg = IcpConfig(max_correspondence_m=1.0, min_correspondence_m=0.25, gate_decay=0.5)
    gates: list[float] = []

    def update(state: int, gate: float) -> tuple[int, float, float]:
        gates.append(gate)
        return state + 1, 0.0 if state >= 2 else 1.0, 0.0  # two big steps, then settled

    run = iterate_with_shrinking_gate(cfg, 0, update)
    assert gates == [1.0, 1.0, 1.0, 0.5, 0.25]
    assert run.converged and run.iterations == 5 and run.gate == 0.25 and run.state == 5


def test_the_loop_stops_when_correspondences_run_out() -> None:
    def update(state: str, gate: float) -> tuple[str, float, float] | None:
        return None

    run = iterate_with_shrinking_gate(IcpConfig(), "start", update)
    assert run.state == "start" and run.iterations == 1 and not run.converged
    out = too_few_correspondences(SE2(1.0, 2.0, 0.3), run.iterations, "icp", score=0.2, matches=3)
    assert out.degenerate and not out.converged and out.details == {"matches": 3, "reason": "too few correspondences"}
