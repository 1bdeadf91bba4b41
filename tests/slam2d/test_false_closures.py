"""Wrong loop closures injected into a run of the office loop (issue 12: "a robust back end that survives a false
closure: inject wrong closures into a run and show the map does not bend").

Each wrong closure enters the pipeline's pose graph the way a verified closure does (``Slam2D._optimize_with``,
the same information as a confident match floored by ``loop_closure.sigma_floor_*``, the same Huber kernel,
the same consistency test against the graph), as the current keyframe is added, and the run goes on from
there. Its relative pose is the true one composed with a known error, so a closure the back end keeps bends
the map by about that error. Measured: ATE (SE(2) alignment) against the simulator's exact poses, beside the
same log run without injections.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidarslam.eval.trajectory import AteResult, ate
from lidarslam.geometry import SE2
from lidarslam.geometry.trajectory import Trajectory
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.slam2d import Slam2D
from lidarslam.slam2d.graph import Edge, information_from_covariance
from lidarslam.types import LaserScan

# keyframe -> (older keyframe, error composed onto their true relative pose); the lap has ~186 keyframes
GROSS = {
    60: (20, SE2(0.8, -0.5, math.radians(8.0))),  # a neighbouring room's doorway
    100: (30, SE2(3.0, 2.0, math.radians(30.0))),  # another room altogether
    130: (70, SE2(2.0, 0.0, 0.0)),  # two metres along the path, ~18 m of travel apart
    160: (90, SE2(0.0, 0.0, math.radians(5.0))),  # the right place, turned 5 degrees
}
ALONG_THE_LOOP = {  # 80 keyframes (~24 m of travel) apart, wrong only along the older keyframe's heading
    "0.5 m": {140: (60, SE2(0.5, 0.0, 0.0))},
    "1.0 m": {140: (60, SE2(1.0, 0.0, 0.0))},
}


class FalseClosures(Slam2D):
    """:class:`Slam2D` that, as keyframe k is added, also closes it to an older keyframe by a wrong closure."""

    def __init__(self, truth: list[SE2], plan: dict[int, tuple[int, SE2]]) -> None:
        super().__init__()
        self.truth, self.plan = truth, plan
        self.injected: list[Edge] = []

    def _add_keyframe(self, index: int, scan: LaserScan, points: np.ndarray, pose: SE2) -> None:
        super()._add_keyframe(index, scan, points, pose)
        k = len(self.keyframes) - 1
        if k not in self.plan:
            return
        c, error = self.plan[k]
        T_true = self.truth[self.keyframes[c].scan_index].between(self.truth[self.keyframes[k].scan_index])
        lcfg = self.config.loop_closure
        confident = information_from_covariance(np.diag([1e-4, 1e-4, 1e-5]), lcfg.sigma_floor_xy_m,
                                                lcfg.sigma_floor_theta_rad)  # fmt: skip
        edge = Edge(c, k, T_true @ error, confident, "loop", lcfg.huber_k)
        self.injected.append(edge)
        self._optimize_with([edge])


def run(scans: list[LaserScan], plan: dict[int, tuple[int, SE2]]) -> tuple[FalseClosures, AteResult]:
    truth = [s.pose for s in scans]
    assert all(p is not None for p in truth)
    slam = FalseClosures(truth, plan)  # type: ignore[arg-type]
    for scan in scans:
        slam.add_scan(scan)
    slam.finish()
    reference = Trajectory.from_se2([s.stamp for s in scans], truth)  # type: ignore[arg-type]
    return slam, ate(slam.trajectory(), reference, alignment="se2")


def kept(slam: FalseClosures) -> list[Edge]:
    """The injected closures still in the final graph."""
    return [e for e in slam.injected if any(g is e for g in slam.graph.edges)]


@pytest.fixture(scope="module", params=["odometry", "lidar only"])
def office(request: pytest.FixtureRequest) -> tuple[str, list[LaserScan], AteResult]:
    """A lap and a bit of the office (drifting odometry, or none), and the ATE of the run without injections."""
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(450), np.random.default_rng(7),
                              with_odometry=request.param == "odometry")  # fmt: skip
    slam, clean = run(scans, {})
    # Clean ATE rmse (2026-12-24): lidar only 0.6 cm; with odometry 2.1 cm (1.1 before the odometry edges could be
    # trusted below the nominal motion model: this simulator's odometry errs 2.5x the model per radian turned
    # and far less per metre, and the keyframe steps' agreement, a 90th percentile over both, trusts its turns
    # too much).
    assert clean.rmse_m < 0.025 and slam.metrics.closures_accepted >= 1  # the true closures of the lap
    return request.param, scans, clean


def test_four_gross_false_closures_are_rejected_and_the_map_stays(office: tuple[str, list, AteResult]) -> None:
    # odometry: clean rmse 1.14 cm / max 2.07; injected 1.02 / 2.21, all four rejected. lidar only: 0.62 / 1.85 both
    _, scans, clean = office
    slam, hit = run(scans, GROSS)
    assert len(slam.injected) == len(GROSS) and not kept(slam)
    assert slam.metrics.closures_rejected_by_graph >= len(GROSS)
    assert hit.rmse_m <= clean.rmse_m + 0.005
    assert hit.max_m <= clean.max_m + 0.02


@pytest.mark.parametrize("name", list(ALONG_THE_LOOP))
def test_a_false_closure_along_the_loop(office: tuple[str, list, AteResult], name: str) -> None:
    # Until 2026-12-24 the 0.5 m one was kept with odometry (the graph spread it over the 80 keyframes between
    # the two within the consistency test's per-edge gates: ATE rmse 16.2 cm); since the odometry edges are
    # weighed by the keyframe steps' agreement with the matches, the 1.0 m one is rejected, and since a poor fit
    # far beyond the calibrated odometry keeps the odometry step (frontend.prior_gate; without it, kept again)
    # the 0.5 m one too. An error across the path (1 m) or of 2 m, or any of >= 5 degrees, always was (above).
    _, scans, clean = office
    slam, hit = run(scans, ALONG_THE_LOOP[name])
    assert not kept(slam)
    assert hit.rmse_m <= clean.rmse_m + 0.005
    assert hit.max_m <= clean.max_m + 0.02


class ForcedClosure(FalseClosures):
    """A wrong closure let into the graph unchecked (as one accepted while little could contradict it)."""

    def _optimize_with(self, new_edges: list[Edge]) -> None:
        if any(e in self.injected for e in new_edges):
            for e in new_edges:
                self.graph.add_edge(e)
            self.graph.optimize()
            self.metrics.closures_accepted += len(new_edges)
            return
        super()._optimize_with(new_edges)


def test_a_false_closure_let_in_early_is_dropped_when_later_closures_contradict_it(
    office: tuple[str, list, AteResult],
) -> None:
    _, scans, _ = office
    truth = [s.pose for s in scans]
    slam = ForcedClosure(truth, {60: (20, SE2(1.5, 0.5, math.radians(4.0)))})  # type: ignore[arg-type]
    for scan in scans:
        slam.add_scan(scan)
    slam.finish()
    assert len(slam.injected) == 1 and not kept(slam)
    assert slam.metrics.closure_reasons.get("contradicted by later closures", 0) >= 1
    gate = slam.config.loop_closure.contradicted_chi2
    assert all(slam.graph.chi2(e) <= gate for e in slam.graph.edges if e.kind == "loop")
    # Measured (2026-12-24): dropped at the lap's end in both conditions, but the map does not heal (ATE rmse
    # 13.0 cm with odometry, 4.0 lidar only; kept: 10.5 / 3.1): the scans tracked while it bent the graph carry
    # the bend. On radish fhw (a) dropping such a closure (chi2 429) takes the ATE from 0.30 to 0.14 m.
