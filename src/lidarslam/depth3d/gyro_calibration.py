"""The gyro checked against the depth: its bias and the camera-IMU rotation, estimated while mapping.

The gyro's rotation is the mapper's strongest prior, and two errors a reader cannot see turn it against the depth: a
rotation between the IMU's axes and the camera's other than the one declared (a device, mount or convention the
reader does not know; ``R_camera_imu`` assumed identity when a bag's ``/tf_static`` lacks the link) and a gyro bias
(raw rates, as ROS IMU topics and most MEMS parts give them; CoreMotion's are compensated). On stray-office-a @10
Hz a declared rotation 10° off took the ATE from 5.4 to 16.8 cm, a bias of 3 °/s to 20.5 cm, both worse than no IMU.

While tracking, each stretch of about ``window_s`` of freely tracked frames closes with its last frame registered to
its first (frame to frame: neither the map nor the fused poses, which the gyro's prior shaped, enter; registered to
the local map instead, a 3 deg/s bias read 1.3), the camera's rotation over it, ``dR_c``, beside the
raw gyro's preintegrated over the same time, ``dR_i``, and its first-order change with the bias (Forster et al.,
"On-Manifold Preintegration for Real-Time Visual-Inertial Odometry", 2017: ``dR_i(b) = dR_i Exp(J b)``). The rotation
``R`` and the bias ``b`` then minimise, under a Huber loss, the residuals of the hand-eye relation (as VINS-Mono
calibrates its camera-IMU rotation online, Qin et al. 2018)::

    r_k = Log((R dR_i,k Exp(J_k b) R^T)^T dR_c,k)

An axis mix-up (one of the 24 rotations that map axes onto axes, put before the declared rotation) that explains the
windows far better than the declared one is fitted too, and the lower cost wins. The standard errors come from the
fit's Jacobian and the residuals' robust spread. The rotation and the bias each replace the declared calibration
only where certain (the standard error of what that part changes in the windows' predicted rotations below a share
of the change) and material: the change, a rate, exceeds ``material_share`` of the prior's own
``gyro_sigma_deg_per_s``. A declared calibration that holds is left as it is, to the bit; while a fit is applied its
standard error widens the prior.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from lidarslam.depth3d.config import GyroCalibrationConfig
from lidarslam.types.depth import ImuSamples


@dataclass(frozen=True)
class GyroFit:
    """The fitted correction: ``rotvec`` (3,) rad, the declared R_camera_imu becomes ``Exp(rotvec) @ R_camera_imu``;
    ``bias`` (3,) rad/s in the IMU's axes, subtracted from the gyro; their standard errors; the windows fitted and
    their median residual before and after (deg). Each part is applied on its own, when certain and material
    (``rotation_applied``, ``bias_applied``); ``applied``: either is."""

    rotvec: NDArray[np.float64]
    bias: NDArray[np.float64]
    rotvec_sigma: NDArray[np.float64]
    bias_sigma: NDArray[np.float64]
    windows: int
    residual_before_deg: float
    residual_after_deg: float
    change_deg_s: float  # the median change of a window's predicted rotation by the applied parts, as a rate
    change_sigma_deg_s: float  # its standard error
    rotation_applied: bool
    bias_applied: bool

    @property
    def applied(self) -> bool:
        return self.rotation_applied or self.bias_applied

    @property
    def applied_rotvec(self) -> NDArray[np.float64]:
        return self.rotvec if self.rotation_applied else np.zeros(3)

    @property
    def applied_bias(self) -> NDArray[np.float64]:
        return self.bias if self.bias_applied else np.zeros(3)

    def as_dict(self) -> dict[str, object]:
        return {"rotation_deg": float(np.degrees(np.linalg.norm(self.rotvec))),
                "rotation_sigma_deg": float(np.degrees(np.linalg.norm(self.rotvec_sigma))),
                "bias_deg_s": float(np.degrees(np.linalg.norm(self.bias))),
                "bias_sigma_deg_s": float(np.degrees(np.linalg.norm(self.bias_sigma))),
                "windows": self.windows, "residual_before_deg": self.residual_before_deg,
                "residual_after_deg": self.residual_after_deg, "change_deg_s": self.change_deg_s,
                "change_sigma_deg_s": self.change_sigma_deg_s, "rotation_applied": self.rotation_applied,
                "bias_applied": self.bias_applied}


def preintegrate(imu: ImuSamples, t0: float, t1: float) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """The raw gyro's rotation from t0 to t1 in the IMU's axes (3, 3) and its Jacobian (3, 3) in the bias:
    ``dR(b) = dR Exp(J b)`` to first order; None when the samples do not cover [t0, t1]."""
    samples = imu.interval(t0, t1)
    if samples is None:
        return None
    times, gyro, _ = samples
    h = np.diff(times)
    steps = Rotation.from_rotvec(0.5 * (gyro[1:] + gyro[:-1]) * h[:, None]).as_matrix()
    R = np.eye(3)
    J = np.zeros((3, 3))
    for step, dt in zip(steps, h, strict=True):
        R = R @ step
        J = step.T @ J - dt * np.eye(3)
    return R, J


@dataclass(eq=False)
class GyroCalibrator:
    """Windows of freely tracked frames, and the fit over them (:func:`fit_gyro`). The mapper calls :meth:`step`
    after every frame and, when :meth:`due`, registers the frame to the window's first (:attr:`start_points`) and
    passes the rotation to :meth:`close`."""

    config: GyroCalibrationConfig = field(default_factory=GyroCalibrationConfig)
    camera: list[NDArray[np.float64]] = field(default_factory=list)  # dR_c of each window
    imu: list[NDArray[np.float64]] = field(default_factory=list)  # dR_i, raw, IMU axes
    jacobian: list[NDArray[np.float64]] = field(default_factory=list)
    durations: list[float] = field(default_factory=list)
    fit: GyroFit | None = None
    start_stamp: float | None = None  # the open window's first frame: stamp, T_world_camera, its points
    start_pose: NDArray[np.float64] | None = None
    start_points: NDArray[np.float64] | None = None
    _open: tuple[NDArray[np.float64], NDArray[np.float64]] = (np.eye(3), np.zeros((3, 3)))  # dR_i and J so far
    _last: float | None = None
    _since_fit: int = 0  # windows added since the last fit

    def step(self, stamp: float, tracked: bool, imu: ImuSamples | None) -> None:
        """The gyro from the previous frame to this one (``tracked``: freely, else the open window ends unused)."""
        if not self.config.enabled or imu is None:
            return
        step = preintegrate(imu, self._last, stamp) if tracked and self._last is not None else None
        self._last = stamp if tracked else None
        if step is None:
            self.start_stamp = self.start_pose = self.start_points = None
            return
        R0, J0 = self._open
        self._open = (R0 @ step[0], step[0].T @ J0 + step[1])

    def due(self, stamp: float) -> bool:
        """Whether the frame at ``stamp`` closes the open window."""
        return self.start_stamp is not None and stamp - self.start_stamp >= self.config.window_s

    def open(self, stamp: float, T_world_camera: NDArray[np.float64], points: NDArray[np.float64]) -> None:
        """A window starts at this frame."""
        if self.config.enabled:
            self.start_stamp, self.start_pose, self.start_points = stamp, T_world_camera.copy(), points
            self._open = (np.eye(3), np.zeros((3, 3)))

    def close(self, stamp: float, R_start_camera: NDArray[np.float64] | None, imu: ImuSamples,
              prior_gyro_sigma_deg_s: float) -> None:
        """The depth's rotation from the window's first frame to this one (None: its registration failed, the
        window is dropped), then a fit when due."""
        if R_start_camera is not None and self.start_stamp is not None:
            self.camera.append(np.asarray(R_start_camera, dtype=np.float64))
            self.imu.append(self._open[0])
            self.jacobian.append(self._open[1])
            self.durations.append(stamp - self.start_stamp)
            self._since_fit += 1
        extra = len(self.camera) - self.config.max_windows
        if extra > 0:
            del self.camera[:extra], self.imu[:extra], self.jacobian[:extra], self.durations[:extra]
        n = len(self.camera)  # a fit every refit_windows, and once many are in, when they have grown by a tenth
        if n >= self.config.min_windows and self._since_fit >= max(self.config.refit_windows, n // 10):
            self.fit = fit_gyro(np.array(self.camera), np.array(self.imu), np.array(self.jacobian),
                                np.array(self.durations), imu.R_camera_imu, self.config, prior_gyro_sigma_deg_s)
            self._since_fit = 0
        self.start_stamp = self.start_pose = self.start_points = None

    def calibrated(self, imu: ImuSamples | None) -> ImuSamples | None:
        """``imu`` with the applied fit: the bias taken off the gyro, the camera-IMU rotation corrected; as given
        while no fit is applied."""
        fit = self.fit
        if imu is None or fit is None or not fit.applied:
            return imu
        R = Rotation.from_rotvec(fit.applied_rotvec).as_matrix() @ imu.R_camera_imu
        return ImuSamples(imu.stamps, imu.accel, imu.gyro - fit.applied_bias, R, imu.accel_sign)


def fit_gyro(camera: NDArray[np.float64], imu: NDArray[np.float64], jacobian: NDArray[np.float64],
             durations: NDArray[np.float64], R_camera_imu: NDArray[np.float64], config: GyroCalibrationConfig,
             prior_gyro_sigma_deg_s: float) -> GyroFit:
    """The rotation correction and bias over windows (K, 3, 3) each of camera and raw IMU rotations and bias
    Jacobians, (K,) seconds long, from the declared ``R_camera_imu``; see the module docstring."""
    Rc, Ri = Rotation.from_matrix(camera), Rotation.from_matrix(imu)
    scale = np.radians(config.huber_deg)
    declared = np.asarray(R_camera_imu, dtype=np.float64)
    prior = scale / np.radians(config.rotation_prior_deg)  # the declared rotation, held like one window at its sigma

    def residuals(x: NDArray[np.float64], R0: NDArray[np.float64]) -> NDArray[np.float64]:
        """The windows' hand-eye residuals (3K,) with the rotation Exp(x[:3]) R0 and the bias x[3:]."""
        moved = Ri * Rotation.from_rotvec(np.einsum("kij,j->ki", jacobian, x[3:]))
        return _hand_eye_residuals(Rc, moved, Rotation.from_rotvec(x[:3]).as_matrix() @ R0)

    # the fine fit about the declared rotation and, where an axis mix-up explains the windows far better, about that
    # one too (its prior then on it): the lower cost wins
    starts = [declared]
    convention = axis_convention(camera, imu, declared, scale)
    if not np.allclose(convention, np.eye(3)):
        starts.append(convention @ declared)
    fits = [least_squares(lambda x, R0=R0: np.concatenate([residuals(x, R0), prior * x[:3]]), np.zeros(6),
                          loss="huber", f_scale=scale, x_scale=np.full(6, 0.01)) for R0 in starts]
    pick = int(np.argmin([f.cost for f in fits]))
    out, R0 = fits[pick], starts[pick]
    r = out.fun[:-3]
    spread = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    try:
        cov = np.linalg.inv(out.jac.T @ out.jac) * spread**2
    except np.linalg.LinAlgError:
        cov = np.full((6, 6), np.inf)
    sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    bias = out.x[3:]
    rotvec = (Rotation.from_rotvec(out.x[:3]) * Rotation.from_matrix(R0 @ declared.T)).as_rotvec()
    r0 = residuals(np.zeros(6), declared)
    rows = out.jac[:-3].reshape(-1, 3, 6)

    def judged(part: NDArray[np.intp], x: NDArray[np.float64]) -> tuple[bool, float, float]:
        """Whether one part (rotation or bias) is applied: what it alone changes in each window's predicted rotation,
        as a rate, against that change's standard error through the fit's covariance (a rotation about the only
        axis turned changes nothing and weighs nothing): certain when the error is small against the change,
        material against the prior's own sigma."""
        change = float(np.median(np.linalg.norm((r0 - residuals(x, declared)).reshape(-1, 3), axis=1) / durations))
        J = rows[:, :, part]
        error = float(np.median(np.sqrt(np.clip(np.einsum("kij,jl,kil->k", J, cov[np.ix_(part, part)], J), 0.0, None))
                                / durations))
        certain = error <= config.certain_share * change
        return bool(certain and change > config.material_share * np.radians(prior_gyro_sigma_deg_s)), change, error

    rotation, bias_part = np.arange(3), np.arange(3, 6)
    rotation_applied, *_ = judged(rotation, np.concatenate([rotvec, np.zeros(3)]))
    bias_applied, *_ = judged(bias_part, np.concatenate([np.zeros(3), bias]))
    both = np.concatenate([rotvec if rotation_applied else np.zeros(3), bias if bias_applied else np.zeros(3)])
    applied = [p for p, on in ((rotation, rotation_applied), (bias_part, bias_applied)) if on]
    _, change, error = judged(np.concatenate(applied) if applied else np.arange(6), both)
    norms = np.linalg.norm(r0.reshape(-1, 3), axis=1), np.linalg.norm(r.reshape(-1, 3), axis=1)
    return GyroFit(rotvec, bias, sigma[:3], sigma[3:], len(camera), float(np.degrees(np.median(norms[0]))),
                   float(np.degrees(np.median(norms[1]))), float(np.degrees(change)),
                   float(np.degrees(error)), rotation_applied, bias_applied)


#: The 24 rotations that map the axes onto the axes (signed permutations): the conventions a reader can mix up.
AXIS_CONVENTIONS = Rotation.create_group("O").as_matrix()
_IDENTITY = int(np.argmin([np.linalg.norm(P - np.eye(3)) for P in AXIS_CONVENTIONS]))


def axis_convention(camera: NDArray[np.float64], imu: NDArray[np.float64], declared: NDArray[np.float64],
                    scale: float, ratio: float = 0.5) -> NDArray[np.float64]:
    """The rotation (3, 3) among :data:`AXIS_CONVENTIONS` that, put before the declared camera-IMU rotation, best
    explains the windows (the robust cost of their hand-eye residuals, bias ignored), taken only when its cost is
    below ``ratio`` of the declared's (identity otherwise): a 90 or 180 degree mix-up of axes lies far outside
    what the fine fit's prior lets it move."""
    Rc, Ri = Rotation.from_matrix(camera), Rotation.from_matrix(imu)
    costs = np.array([_huber_cost(_hand_eye_residuals(Rc, Ri, P @ declared), scale) for P in AXIS_CONVENTIONS])
    best = int(np.argmin(costs))
    return AXIS_CONVENTIONS[best] if costs[best] < ratio * costs[_IDENTITY] else np.eye(3)


def _hand_eye_residuals(Rc: Rotation, Ri: Rotation, R: NDArray[np.float64]) -> NDArray[np.float64]:
    """(3K,) Log((R Ri R^T)^T Rc) of K windows: the depth's rotations Rc against the gyro's Ri seen through R."""
    predicted = Rotation.from_matrix(R) * Ri * Rotation.from_matrix(R.T)
    return np.asarray((predicted.inv() * Rc).as_rotvec().ravel(), dtype=np.float64)


def _huber_cost(r: NDArray[np.float64], scale: float) -> float:
    a = np.abs(r)
    return float(np.sum(np.where(a <= scale, 0.5 * a * a, scale * a - 0.5 * scale * scale)))
