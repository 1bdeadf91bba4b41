"""The session kinds: which pipeline class maps a session of each kind, its parameters' checks, building one.

``PIPELINES`` is the registry (kind -> class, each behind the :class:`lidarslam.service.pipeline_base.Pipeline`
contract): :class:`lidarslam.service.scan_pipeline.ScanPipeline` (``lidar2d``) and
:class:`lidarslam.service.depth_pipeline.DepthPipeline` (``depth``). A new kind is one class and one line here.
"""

from __future__ import annotations

from typing import Any

from lidarslam.errors import ConfigError, LidarSlamError, ServiceError
from lidarslam.service.codec import UploadError, check_finite
from lidarslam.service.config_bounds import check_config
from lidarslam.service.depth_pipeline import DepthPipeline
from lidarslam.service.in_map import BaseMap
from lidarslam.service.pipeline_base import SKIP_ENCODING, FramePipeline, Pipeline
from lidarslam.service.scan_pipeline import ScanPipeline, se2_to_matrix4

__all__ = [
    "KINDS",
    "PIPELINES",
    "SKIP_ENCODING",
    "Pipeline",
    "PipelineUnavailableError",
    "SessionPipeline",
    "new_pipeline",
    "se2_to_matrix4",
    "validate_params",
    "warm_up_pipelines",
]

PIPELINES: dict[str, type[FramePipeline]] = {"lidar2d": ScanPipeline, "depth": DepthPipeline}
KINDS = tuple(PIPELINES)


def validate_params(kind: str, params: dict[str, Any], *, max_beams: int, max_pixels: int) -> dict[str, Any]:
    """Check the sensor parameters of a new session; returns them normalised. Raises UploadError (422)."""
    cls = PIPELINES.get(kind)
    if cls is None:
        raise UploadError(f"kind must be one of {list(KINDS)}, got {kind!r}", 422, "kind")
    out = cls.check_params(params, max_beams=max_beams, max_pixels=max_pixels)
    rate = params.get("rate_hz")
    if rate is not None:
        r = check_finite(rate, "rate_hz")
        if not 0 < r <= 1000:
            raise UploadError("rate_hz must be in (0, 1000]", 422, "rate_hz")
        out["rate_hz"] = r
    config = params.get("config")
    if config is not None:
        out["config"] = check_config(kind, config)
    return out


class SessionPipeline:
    """The one pipeline class of the checkpoints written before there was one class per kind: such a checkpoint
    unpickles as its kind's class (the same attributes), so that it stays usable."""

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__class__ = PIPELINES[state["kind"]]  # type: ignore[assignment]
        self.__setstate__(state)


class PipelineUnavailableError(ServiceError):
    """The pipeline's module is not installed (yet): frames stay pending until a worker that has it runs."""


def _build(kind: str, params: dict[str, Any], base: BaseMap | None) -> FramePipeline:
    cls = PIPELINES.get(kind)
    if cls is None:
        raise ServiceError(f"unknown session kind {kind!r}")
    try:
        return cls(params, base)  # type: ignore[call-arg]
    except ConfigError as err:
        raise UploadError(f"config: {err}", 422, "config") from err


def new_pipeline(kind: str, params: dict[str, Any], base: BaseMap | None = None) -> Pipeline:
    """A fresh pipeline (in the map ``base`` when given); wraps unexpected pipeline construction errors."""
    try:
        return _build(kind, params, base)
    except ModuleNotFoundError as err:
        raise PipelineUnavailableError(f"the {kind} pipeline is not available in this installation: {err}") from err
    except UploadError:
        raise
    except LidarSlamError as err:
        raise UploadError(f"cannot build the {kind} pipeline: {err}", 422, "config") from err


def warm_up_pipelines() -> None:
    """Import every pipeline, the native libraries they load on first use (GTSAM, small_gicp, Open3D) and compile
    the 2D kernels before the first frame: on a cold start that takes seconds, which the first live frames would
    otherwise wait for, and a frame stopped over its time budget in the middle of a native import would leave
    that library unusable in the worker (tests/reliability/test_frame_budget.py saw GTSAM's types half
    registered and every later frame of the session failing)."""
    from lidarslam.depth3d.registration import load_backends
    from lidarslam.posegraph import load_gtsam

    for kind in KINDS:
        try:
            _build(kind, {}, None)
        except (ImportError, LidarSlamError):
            continue  # that pipeline is unavailable: its sessions wait (PipelineUnavailableError)
    for load in (load_gtsam, load_backends):
        try:
            load()
        except ImportError:
            continue  # not installed: the pipelines that need it say so when they are built
    try:
        from lidarslam.slam2d._kernels import warm_up
    except ImportError:
        return
    warm_up()
