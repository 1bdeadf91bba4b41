"""Configuration of the 3D mapper: one frozen dataclass per stage under :class:`MapperConfig`.

Defaults work on real iPhone LiDAR and Kinect frames without per-capture tuning. ``config_from_dict``
builds a config from a JSON/TOML mapping (unknown keys are errors); ``config_to_dict`` is its inverse.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from lidarslam.configfile import override
from lidarslam.depth3d.refine import REFINE_WHEN, RefineConfig
from lidarslam.depth3d.registration import BACKENDS, RegistrationConfig
from lidarslam.errors import ConfigError


@dataclass(frozen=True)
class PreprocessConfig:
    """Which pixels become points. stride 0 picks one so that frames are about 256 px wide (keyframes, the map);
    the tracking source takes every ``track_stride``-th pixel of that grid, voxel-averaged at ``voxel_m`` (the
    local map's voxel is ``keyframes.target_voxel_m``). A frame more than ``dense_after_s`` after the last one
    (a 10 Hz stream, a gap) moved further and leaves more time: its source is denser (``dense_track_stride``,
    ``dense_voxel_m``; measured on stray-office-a @10 Hz: ATE 15.7 -> 9.6 cm, where @60 Hz it gained nothing
    for 3x the time). ``max_depth_m`` 8 (was 4): the far end of a corridor is what pins the translation along it
    (3dscanner-corridor frames 150-259: ATE 332 -> 122 cm); stray-office-a @60 Hz 7.8 -> 5.9 cm, @10 Hz 6.75 ->
    5.88, without the IMU 14.5 -> 12.75; 7-Scenes-200 6.74 unchanged (the Kinect sees no further); 14-15 -> 17.6
    ms CPU a frame @60 Hz."""

    min_confidence: int = 1
    min_depth_m: float = 0.1
    max_depth_m: float = 8.0
    stride: int = 0
    track_stride: int = 2
    voxel_m: float = 0.08
    dense_after_s: float = 0.05
    dense_track_stride: int = 1
    dense_voxel_m: float = 0.05
    min_points: int = 150
    scale_depth_m: float = 0.6


@dataclass(frozen=True)
class GyroCalibrationConfig:
    """``enabled``: estimate and apply (off: the declared calibration always). ``window_s``: the stretch of freely
    tracked frames one residual spans. ``min_windows`` before a fit, then a fit every ``refit_windows`` more (and
    every tenth more of those held: 57 ms a fit at 400), over the latest ``max_windows`` (a slowly wandering bias is
    followed; the fit's cost stays bounded).
    ``huber_deg``: the loss's scale; ``rotation_prior_deg``: how far the declared camera-IMU rotation is trusted
    (a robust prior of one window's weight: a few windows, or a turn about one axis, leave it where it is).
    ``certain_share``: the standard error of a
    fit's change to the predicted rotations (a rate) must stay below this share of the change; ``material_share``:
    the change against the prior's gyro sigma. Measured on stray-office-a with its imu.csv given a bias or a wrong
    rotation, on and off: docs/BENCHMARKS.md, ``bench_depth3d.py --imu-faults``."""

    enabled: bool = True
    window_s: float = 0.5
    min_windows: int = 3
    refit_windows: int = 1
    max_windows: int = 400
    huber_deg: float = 0.5
    rotation_prior_deg: float = 5.0
    certain_share: float = 0.33
    material_share: float = 0.5


@dataclass(frozen=True)
class MotionConfig:
    """Constant-velocity prediction from the poses of the last ``velocity_window_s``, scaled by ``damping``;
    with ``use_gyro`` and IMU samples, the rotation comes from the integrated gyro instead. The prediction is
    also a prior weighed against each registration (:mod:`lidarslam.depth3d.motion`): rotation sigma
    ``gyro_sigma_deg_per_s`` times the interval, translation sigma 0.5 ``accel_sigma_m_per_s2`` dt² (0: off).
    With ``use_accel`` the predicted translation is dead-reckoned from the accelerometer instead
    (:func:`lidarslam.depth3d.motion.inertial_step`; ``accel_sign`` -1 is CoreMotion's convention, i.e. iPhone
    captures: the reading is minus the specific force), its velocity corrected by ``velocity_gain`` of each
    registration's position innovation. A frame more than ``prior_after_s`` after the last tracked one then gets
    ``prior_iterations`` Gauss-Newton steps of GICP with the prior inside (:mod:`lidarslam.depth3d.prior_gicp`):
    stray-office-a @10 Hz, six subsampling phases, median ATE 11.5 -> 7.0 cm for +10-14 ms a frame; at 60 Hz
    (every frame, 5 steps) it followed the depth's scale, 3.6 % longer than ARKit's: 7.8 -> 8.5 cm, so off.

    Without an IMU (or for the part it does not give) the prior is the constant velocity itself
    (:func:`lidarslam.depth3d.motion.constant_velocity_information`): sigma ``a dt (0.5 dt + velocity_window_s)``
    with ``a`` = ``cv_accel_sigma_m_per_s2`` for the translation and ``cv_angular_accel_sigma_rad_per_s2`` for the
    rotation (0: off), once ``cv_warmup_s`` of tracked motion is in the velocity (a sweep that starts at full speed
    is not held back by the zero it starts from). Against a registration its information is scaled by the
    registration's mean cost per matched point over ``cv_reference_cost`` (the a-posteriori variance factor:
    small_gicp's Hessian assumes unit-weight residuals, so a frame that matches worse leans more on the prior).
    stray-office-a without imu.csv,
    ATE median of start frames 0-2 @60 Hz / of the six 10 Hz phases: off 20.5 / 21.8 cm; 1 m/s², 1 rad/s²
    13.0 / 11.3; with the cost scaling 12.7 / 12.0, and the synthetic sweeps 3.6 -> 0.6 cm (off: 0.06; the
    warm-up: 0.63 -> 0.56); 2 / 2 16.2 / 15.6; 0.5 / 1 19.5 / 10.3; 1 / 0.5 25.7 / 12.1; the prior only along
    the Hessian's weak directions (generalised eigenvalues below 1 / 3 / 10, measured, removed) 12.7 / 14.3,
    12.2 / 13.9, 11.2 / 12.0; every frame's prior-inside GICP at 60 Hz 14.1
    (and 55 frames/s)."""

    velocity_window_s: float = 0.1
    damping: float = 1.0
    use_gyro: bool = True
    max_coast_s: float = 0.5
    gyro_sigma_deg_per_s: float = 0.3
    accel_sigma_m_per_s2: float = 14.4
    use_accel: bool = True
    accel_sign: float = -1.0
    gravity_window_s: float = 2.0
    velocity_gain: float = 0.2
    prior_iterations: int = 3
    prior_after_s: float = 0.05
    cv_accel_sigma_m_per_s2: float = 1.0
    cv_angular_accel_sigma_rad_per_s2: float = 1.0
    cv_warmup_s: float = 0.3
    cv_reference_cost: float = 0.0075
    gyro_calibration: GyroCalibrationConfig = field(default_factory=GyroCalibrationConfig)


@dataclass(frozen=True)
class TrackingConfig:
    """When a registration is trusted; a failed one triggers re-localisation, then the prediction is kept.
    After ``restart_after_lost`` lost frames in a row the next lost one is taken at its prediction and made a
    keyframe, so that a view turned away from the local map (a fast turn) does not stay lost for good.
    Measured on the six 10 Hz subsampling phases of stray-office-a: with min_fitness 0.5 and no restart two
    phases lost track for good in the turn (92-93 cm ATE); with both, none (median 17.8 -> 11.5 cm).
    Before re-localising, a frame whose GICP was not trusted gets ``prior_rescue_iterations`` Gauss-Newton steps of
    GICP with the motion prior inside from the prediction (0: off; only with an IMU prior and frames more than
    ``motion.prior_after_s`` apart), trusted on the same terms (fitness at its pose, correction).

    Along a translation direction the depth does not constrain (a corridor's axis: the GICP Hessian's translation
    eigenvalue below ``degenerate_ratio`` of its largest) the frame keeps the prediction's translation instead of
    the registration's (:func:`lidarslam.depth3d.tracking.hold_degenerate`; 0: off), once the prediction knows
    something (an inertial step, or ``motion.cv_warmup_s`` of velocity: held from the start, a synthetic corridor
    walk at 0.01 kept its zero initial velocity and walked 0.09 of 9.8 m). 3dscanner-corridor (no IMU,
    5 Hz): the weak direction lay within 6 degrees of ARKit's walking direction on most frames, the errors were
    along it (ARKit's along-track steps alone in our trajectory: ATE 189 -> 27 cm), and the registration walked
    the corridor 20 % short in stretches. Ratio 0.002: 186 cm (nothing held), 0.005: 50, 0.01: 51 (stray-office-a
    without IMU 9.6 / 9.0 cm against 9.1 without the hold), but 0.01 holds the synthetic corridor's pillar frames."""

    min_fitness: float = 0.3
    max_correction_m: float = 0.25
    max_correction_deg: float = 20.0
    relocalize_keyframes: int = 30
    relocalize_correspondence_m: float = 0.3
    restart_after_lost: int = 3
    prior_rescue_iterations: int = 10
    degenerate_ratio: float = 0.005


@dataclass(frozen=True)
class KeyframeConfig:
    """A new keyframe after this much motion; the local map is the last ``local_map_size`` keyframes, refreshed
    (merge, covariances, KD-tree: 30-80 ms at 10 Hz) once ``local_map_every`` keyframes were added, or at once
    when a frame does not fit it. Every 2nd keyframe was measured (CPU ms per frame): stray-office-a @10 Hz ATE
    12.0 -> 10.4 cm, mean 36 -> 29 ms, worst 252 -> 93 ms; @60 Hz 7.8 -> 6.9 cm; 7-Scenes 0.90 -> 0.87 cm; but
    in the service (no IMU, 16-bit depth) the lagging map costs the fast turns of frames 456-498 more ICP
    iterations, 80-100 ms on consecutive frames, and the live map's age p95 rose from 0.2-0.35 s to 1.1-1.3 s:
    so 1 by default."""

    translation_m: float = 0.08
    rotation_deg: float = 6.0
    local_map_size: int = 12
    local_map_every: int = 1
    target_voxel_m: float = 0.04


@dataclass(frozen=True)
class LoopConfig:
    """Loop candidates: keyframes ``min_keyframe_gap`` back, within ``radius_m``, viewing within ``max_angle_deg``;
    accepted when ICP of the new keyframe's tracking points against the candidate and its neighbours matches
    a fraction ``min_fitness`` of them (the overlap test) with a correction under ``max_correction_m``.
    Verification is spread over frames: each new keyframe queues its two nearest candidates (the newest
    ``max_queued`` are kept), each tracked frame verifies one: ``coarse_iterations`` of ICP of every
    ``coarse_stride``-th point first, which must match ``coarse_min_fitness`` of them, then ICP of all points."""

    enabled: bool = True
    radius_m: float = 0.8
    max_angle_deg: float = 45.0
    min_keyframe_gap: int = 15
    min_fitness: float = 0.75
    max_correction_m: float = 0.3
    max_queued: int = 4
    coarse_stride: int = 4
    coarse_iterations: int = 8
    coarse_min_fitness: float = 0.4
    odometry_sigma_m: float = 0.01
    odometry_sigma_rad: float = 0.01
    loop_sigma_m: float = 0.01
    loop_sigma_rad: float = 0.01


@dataclass(frozen=True)
class MapConfig:
    """The voxel-hashed global map, its outlier filters and the TSDF mesh."""

    voxel_m: float = 0.02
    sor_neighbors: int = 16
    sor_std_ratio: float = 2.0
    radius_m: float = 0.05
    radius_min_neighbors: int = 4
    tsdf_voxel_m: float = 0.02
    tsdf_truncation_m: float = 0.08


@dataclass(frozen=True)
class SeedConfig:
    """The seed replica: Open3D point-to-point ICP of each frame against the whole global map,
    statistical outlier removal and downsampling of the map every ``filter_every`` frames."""

    max_correspondence_m: float = 0.05
    filter_every: int = 10
    sor_neighbors: int = 20
    sor_std_ratio: float = 2.0
    map_voxel_m: float = 0.02


@dataclass(frozen=True)
class MapperConfig:
    """mode: "default" (frame-to-local-map, loop closure, pose graph) or "seed" (the paper's pipeline)."""

    mode: str = "default"
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    map: MapConfig = field(default_factory=MapConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    seed: SeedConfig = field(default_factory=SeedConfig)

    def __post_init__(self) -> None:
        if self.mode not in ("default", "seed"):
            raise ConfigError(f"mapper mode must be 'default' or 'seed', got '{self.mode}'")
        if self.registration.backend not in BACKENDS:
            raise ConfigError(
                f"registration.backend must be one of {', '.join(BACKENDS)}, got '{self.registration.backend}'"
            )
        if self.refine.when not in REFINE_WHEN:
            raise ConfigError(f"refine.when must be one of {', '.join(REFINE_WHEN)}, got '{self.refine.when}'")
        if self.preprocess.voxel_m <= 0 or self.map.voxel_m <= 0:
            raise ConfigError("preprocess.voxel_m and map.voxel_m must be positive")


def for_backend(name: str, base: MapperConfig | None = None) -> MapperConfig:
    """A config for a CLI back end name: a registration back end, or "seed" for the seed replica."""
    base = base or MapperConfig()
    if name == "seed":
        return dataclasses.replace(base, mode="seed")
    if name not in BACKENDS:
        raise ConfigError(f"unknown backend '{name}' (known: seed, {', '.join(BACKENDS)})")
    return dataclasses.replace(base, mode="default", registration=dataclasses.replace(base.registration, backend=name))


def config_from_dict(data: dict[str, Any]) -> MapperConfig:
    """A MapperConfig from nested mappings; missing keys keep their defaults."""
    return override(MapperConfig(), data, "mapper")


def config_to_dict(config: MapperConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)
