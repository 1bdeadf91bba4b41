"""The 2D scan-matching benchmark: every method on the same scan pairs, from the same perturbed guesses.

For pair (i, j) the reference relative pose of the two lasers is
``T_ref_cur = inv(pose_i @ T_base_laser) @ (pose_j @ T_base_laser)``, where ``pose`` is the scans' reference
pose (simulated ground truth, the SLAM-corrected poses of the radish logs) or their odometry when nothing
better exists; or the pairs and their relative poses come from a relations file (:func:`relation_pairs`,
the Freiburg benchmark's mit-csail relations). Every method starts from the reference plus a seeded
uniform offset of up to ``noise_xy_m`` per axis and ``noise_theta_deg``, is timed with
``time.perf_counter`` around the whole call (feature extraction of both scans included), and is scored by
its pose error (only when the reference is better than odometry) and by the seed's feature error
(:mod:`lidarslam.eval.features`), computed the same way for every method. A method that raises a
:class:`LidarSlamError` on a pair counts as a failure there and is scored at its initial guess.

:func:`run_trapezoid` (in :mod:`lidarslam.experiments.trapezoid`) is the seed's real-world experiment in
simulation: ten RPLIDAR A2 scans of the trapezoidal platform, nine aligned to the first, the platform's edge
lengths measured from the merged points.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from lidarslam.errors import EvalError, LidarSlamError
from lidarslam.eval.features import FeatureErrorResult, feature_error
from lidarslam.eval.pose import PoseError, pose_error, summarize_pose_errors
from lidarslam.eval.relations import Relations
from lidarslam.experiments.pairs import (
    METHODS,
    POSE_REFERENCES,
    ReferenceKind,
    ReferencePair,
    perturbed,
    reference_relative,
)
from lidarslam.experiments.trapezoid import trapezoid_scans
from lidarslam.geometry import SE2
from lidarslam.scan2d.features import FeatureSet, extract_features
from lidarslam.scan2d.matcher import MatchFn, estimate_of, library_matcher
from lidarslam.sim import sensors, simulate_sequence, worlds
from lidarslam.types.scan import LaserScan


@dataclass(frozen=True)
class MatchBenchConfig:
    """pairs: how many pairs (None: all the log allows); pairs are (start + k*stride, start + (k+1)*stride).
    noise_xy_m / noise_theta_deg: half-width of the uniform offset added to the reference for the initial
    guess, per axis (m) and in heading (deg). seed: of that offset. warmup: one untimed call per method first
    (imports, caches). repeats: each match is timed this many times and the fastest kept (the estimate is
    the first run's; on a shared machine the minimum filters out the other processes' load); the repeats
    go round all methods in turn."""

    methods: tuple[str, ...] = METHODS
    pairs: int | None = 50
    start: int = 0
    stride: int = 1
    noise_xy_m: float = 0.1
    noise_theta_deg: float = 5.0
    seed: int = 0
    warmup: bool = True
    repeats: int = 1

    def __post_init__(self) -> None:
        if self.repeats < 1:
            raise EvalError(f"bench repeats must be >= 1, got {self.repeats}")
        if self.stride < 1 or self.start < 0 or (self.pairs is not None and self.pairs < 1):
            raise EvalError(f"bench needs stride >= 1, start >= 0, pairs >= 1; got {self}")
        if self.noise_xy_m < 0.0 or self.noise_theta_deg < 0.0:
            raise EvalError("bench initial-guess noise must be non-negative")


@dataclass(frozen=True)
class PairRecord:
    """One method on one pair. Pose-error fields are None when the reference is odometry only."""

    method: str
    ref_index: int
    cur_index: int
    T_est: SE2
    T_reference: SE2
    T_initial: SE2
    ms: float
    failed: bool
    converged: bool
    degenerate: bool
    trans_err_m: float | None
    rot_err_deg: float | None
    success: bool | None
    feature_err_mean_m: float
    feature_err_max_m: float
    feature_count: int


@dataclass(frozen=True)
class MethodSummary:
    """One row of the benchmark table (the ``--json`` keys); pose-error entries None without a reference.

    feature_err_mean_m: mean over the pairs of each pair's mean feature error (the seed's figure);
    feature_err_max_m: median over the pairs of each pair's max error (the seed's per-pair "max");
    feature_err_max_all_m: the largest error of any pair (dominated by the extractor's rare outliers:
    a wall cut differently in the two scans), for completeness."""

    method: str
    pairs: int
    median_trans_err_m: float | None
    p90_trans_err_m: float | None
    median_rot_err_deg: float | None
    success_rate: float | None
    feature_err_mean_m: float
    feature_err_max_m: float
    median_ms: float
    p90_ms: float
    failures: int
    reference: str
    feature_err_max_all_m: float = float("nan")

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class MatchBenchResult:
    summaries: tuple[MethodSummary, ...]
    records: tuple[PairRecord, ...]
    reference: str
    pair_indices: tuple[tuple[int, int], ...]
    config: MatchBenchConfig

    def summary(self, method: str) -> MethodSummary:
        for row in self.summaries:
            if row.method == method:
                return row
        raise EvalError(f"no method {method!r} in this benchmark (have {[r.method for r in self.summaries]})")


def pair_indices(count: int, config: MatchBenchConfig) -> list[tuple[int, int]]:
    """The (ref, cur) index pairs of a log of ``count`` scans."""
    out: list[tuple[int, int]] = []
    i = config.start
    while i + config.stride < count and (config.pairs is None or len(out) < config.pairs):
        out.append((i, i + config.stride))
        i += config.stride
    if not out:
        raise EvalError(f"a log of {count} scans has no pair from scan {config.start} with stride {config.stride}")
    return out


def relation_pairs(
    scans: Sequence[LaserScan], relations: Relations, *, max_dt_s: float = 0.01, max_span_s: float = 1.0
) -> list[ReferencePair]:
    """The benchmark pairs given by a relations file: for each relation ``T_t1_t2`` (robot base) whose two
    stamps match scans within ``max_dt_s`` and lie at most ``max_span_s`` apart (local relations, not loop
    closures), ``(i, j, inv(T_base_laser_i) @ T_t1_t2 @ T_base_laser_j)``; sorted by the first stamp."""
    stamps = np.array([s.stamp for s in scans], dtype=np.float64)
    order = np.argsort(stamps, kind="stable")
    out: list[ReferencePair] = []
    for t1, t2, T in sorted(zip(relations.t1, relations.t2, relations.poses, strict=True), key=lambda r: r[0]):
        if abs(t2 - t1) > max_span_s:
            continue
        idx = []
        for t in (t1, t2):
            pos = int(np.clip(np.searchsorted(stamps[order], t), 1, max(len(scans) - 1, 1)))
            cand = [int(order[k]) for k in (pos - 1, pos) if 0 <= k < len(scans)]
            best = min(cand, key=lambda k: abs(stamps[k] - t))
            idx.append(best if abs(stamps[best] - t) <= max_dt_s else -1)
        i, j = idx
        if i >= 0 and j >= 0 and i != j:
            out.append((i, j, scans[i].T_base_laser.inverse() @ T @ scans[j].T_base_laser))
    if not out:
        raise EvalError(f"no relation (of {len(relations)}) matches two scans within {max_dt_s} s")
    return out


def _summarize(method: str, records: list[PairRecord], reference: ReferenceKind) -> MethodSummary:
    ms = np.array([r.ms for r in records])
    fmean = np.array([r.feature_err_mean_m for r in records])
    fmax = np.array([r.feature_err_max_m for r in records])
    has_pose = reference in POSE_REFERENCES
    stats = summarize_pose_errors(
        [PoseError(r.trans_err_m or 0.0, r.rot_err_deg or 0.0) for r in records] if has_pose else []
    )
    return MethodSummary(
        method=method,
        pairs=len(records),
        median_trans_err_m=stats.median_trans_m if has_pose else None,
        p90_trans_err_m=stats.p90_trans_m if has_pose else None,
        median_rot_err_deg=stats.median_rot_deg if has_pose else None,
        success_rate=stats.success_rate if has_pose else None,
        feature_err_mean_m=float(np.nanmean(fmean)) if np.any(np.isfinite(fmean)) else float("nan"),
        feature_err_max_m=float(np.nanmedian(fmax)) if np.any(np.isfinite(fmax)) else float("nan"),
        feature_err_max_all_m=float(np.nanmax(fmax)) if np.any(np.isfinite(fmax)) else float("nan"),
        median_ms=float(np.median(ms)),
        p90_ms=float(np.percentile(ms, 90.0)),
        failures=sum(r.failed for r in records),
        reference=reference,
    )


def _pairs_and_truths(
    scans: Sequence[LaserScan], reference: ReferenceKind, cfg: MatchBenchConfig,
    reference_pairs: Sequence[ReferencePair] | None,
) -> tuple[list[tuple[int, int]], list[SE2]]:
    """The benchmark's pairs and their reference ``T_ref_cur``: the given reference pairs (the first
    ``cfg.pairs``), else consecutive pairs posed by the scans' reference."""
    if reference_pairs is None:
        pairs = pair_indices(len(scans), cfg)
        return pairs, [reference_relative(scans, i, j, reference) for i, j in pairs]
    chosen = list(reference_pairs)[: cfg.pairs] if cfg.pairs is not None else list(reference_pairs)
    if not chosen:
        raise EvalError("bench was given no reference pairs")
    return [(i, j) for i, j, _ in chosen], [T for _, _, T in chosen]


def _match_pair(fns: Mapping[str, MatchFn], ref: LaserScan, cur: LaserScan, T_init: SE2,
                repeats: int) -> tuple[dict[str, tuple[SE2, bool, bool, bool]], dict[str, float]]:
    """Every method on one pair: ({method: (T_est, converged, degenerate, failed)} of the first run, {method:
    fastest ms}). The repeats interleave the methods, so a burst of load elsewhere does not fall on one only."""
    outcome: dict[str, tuple[SE2, bool, bool, bool]] = {}
    best_ms: dict[str, float] = dict.fromkeys(fns, math.inf)
    for rep in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            try:
                T_out, conv, degen = estimate_of(fn(ref, cur, T_init))
                fail = False
            except LidarSlamError:
                T_out, conv, degen, fail = T_init, False, False, True
            best_ms[name] = min(best_ms[name], (time.perf_counter() - t0) * 1000.0)
            if rep == 0:
                outcome[name] = (T_out, conv, degen, fail)
    return outcome, best_ms


def _record(name: str, pair: tuple[int, int], T_true: SE2, T_init: SE2, outcome: tuple[SE2, bool, bool, bool],
            ms: float, features: tuple[FeatureSet | None, FeatureSet | None], reference: ReferenceKind) -> PairRecord:
    """One method's estimate of one pair, scored: the pose error (against a pose reference) and the feature
    residual (when both scans have features)."""
    (i, j), (f_ref, f_cur) = pair, features
    T_est, converged, degenerate, failed = outcome
    ferr: FeatureErrorResult | None = (
        feature_error(f_ref, f_cur, T_est) if f_ref is not None and f_cur is not None else None
    )
    perr = pose_error(T_est, T_true) if reference in POSE_REFERENCES else None
    return PairRecord(
        method=name, ref_index=i, cur_index=j, T_est=T_est, T_reference=T_true, T_initial=T_init,
        ms=ms, failed=failed, converged=converged, degenerate=degenerate,
        trans_err_m=perr.trans_m if perr else None, rot_err_deg=perr.rot_deg if perr else None,
        success=(perr.is_success() and not failed) if perr else None,
        feature_err_mean_m=ferr.mean_m if ferr else float("nan"),
        feature_err_max_m=ferr.max_m if ferr else float("nan"),
        feature_count=ferr.count if ferr else 0,
    )  # fmt: skip


def run_match_benchmark(
    scans: Sequence[LaserScan],
    *,
    reference: ReferenceKind,
    config: MatchBenchConfig | None = None,
    matchers: Mapping[str, MatchFn] | None = None,
    progress: Callable[[int], None] | None = None,
    reference_pairs: Sequence[ReferencePair] | None = None,
) -> MatchBenchResult:
    """Run every method of ``config.methods`` (through :func:`library_matcher`) and every extra ``matchers``
    entry (e.g. peer libraries) on the same pairs and initial guesses. ``progress(k)`` is called after each
    pair with the number of pairs done. ``reference_pairs`` (e.g. from :func:`relation_pairs`) replaces the
    consecutive pairs and the scans' poses: the first ``config.pairs`` of them are used."""
    cfg = config or MatchBenchConfig()
    fns: dict[str, MatchFn] = {m: library_matcher(m) for m in cfg.methods}
    fns.update(matchers or {})
    if not fns:
        raise EvalError("bench needs at least one method")
    pairs, truths = _pairs_and_truths(scans, reference, cfg, reference_pairs)
    rng = np.random.default_rng(cfg.seed)
    initials = [perturbed(T, rng, cfg.noise_xy_m, cfg.noise_theta_deg) for T in truths]
    features: dict[int, FeatureSet | None] = {}

    def features_of(k: int) -> FeatureSet | None:
        if k not in features:
            try:
                features[k] = extract_features(scans[k])
            except LidarSlamError:
                features[k] = None
        return features[k]

    if cfg.warmup:
        i0, j0 = pairs[0]
        for fn in fns.values():
            with contextlib.suppress(LidarSlamError):
                fn(scans[i0], scans[j0], initials[0])
    by_method: dict[str, list[PairRecord]] = {name: [] for name in fns}
    for k, ((i, j), T_true, T_init) in enumerate(zip(pairs, truths, initials, strict=True)):
        f_ref, f_cur = features_of(i), features_of(j)
        outcome, best_ms = _match_pair(fns, scans[i], scans[j], T_init, cfg.repeats)
        for name in fns:
            by_method[name].append(_record(name, (i, j), T_true, T_init, outcome[name], best_ms[name],
                                           (f_ref, f_cur), reference))  # fmt: skip
        if progress is not None:
            progress(k + 1)
    summaries = tuple(_summarize(name, recs, reference) for name, recs in by_method.items())
    records = tuple(r for recs in by_method.values() for r in recs)
    return MatchBenchResult(summaries, records, reference, tuple(pairs), cfg)


# ------------------------------------------------------------------------------------------ simulated logs

SIM_WORLDS: tuple[str, ...] = ("office", "corridor", "trapezoid")
SIM_SENSORS: tuple[str, ...] = ("sick", "hokuyo", "rplidar")


def simulated_log(spec: str, *, count: int = 101, seed: int = 0) -> list[LaserScan]:
    """Scans of a simulated log named ``sim:WORLD[:SENSOR]`` with exact poses (reference ``ground_truth``).

    WORLD: ``office`` (``count`` scans along :func:`worlds.office_path`, 0.2 m / at most 5 deg apart),
    ``corridor`` (``count`` scans 0.2 m apart down a 2 m wide corridor: degenerate along it), ``trapezoid``
    (the trapezoid experiment's ten RPLIDAR A2 scans from random viewpoints; SENSOR is ignored).
    SENSOR: ``sick`` (default, SICK LMS 361 beams), ``hokuyo`` (URG-04LX), ``rplidar`` (A2, 360 deg).
    """
    parts = spec.split(":")
    if len(parts) not in (2, 3) or parts[0] != "sim" or parts[1] not in SIM_WORLDS:
        raise EvalError(f"simulated log {spec!r}: expected sim:WORLD[:SENSOR], WORLD one of {', '.join(SIM_WORLDS)}")
    sensor_name = parts[2] if len(parts) == 3 else "sick"
    models = {"sick": sensors.SICK_LMS, "hokuyo": sensors.HOKUYO_URG, "rplidar": sensors.RPLIDAR_A2}
    if sensor_name not in models:
        raise EvalError(f"simulated log {spec!r}: sensor {sensor_name!r} is not one of {', '.join(SIM_SENSORS)}")
    if count < 2:
        raise EvalError(f"a simulated log needs at least 2 scans, got {count}")
    rng = np.random.default_rng(seed)
    if parts[1] == "trapezoid":
        return trapezoid_scans(seed)
    if parts[1] == "office":
        return simulate_sequence(worlds.office(), models[sensor_name], worlds.office_path(count), rng)
    poses = [SE2(-20.0 + 0.2 * k, 0.3 * math.sin(0.1 * k), 0.05 * math.cos(0.1 * k)) for k in range(count)]
    return simulate_sequence(worlds.corridor(), models[sensor_name], poses, rng)


