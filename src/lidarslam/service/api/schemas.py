"""Request and response models of the API, and the OpenAPI description of a frame upload's bodies."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class CreateSession(BaseModel):
    """Body of ``POST /api/v1/sessions``: the kind and the sensor's parameters."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["lidar2d", "depth"]
    name: str = Field("", max_length=200)
    angles: list[float] | None = Field(None, description="lidar2d: beam angles, radians", max_length=100_000)
    angle_min: float | None = Field(None, description="lidar2d: first beam angle, radians")
    angle_increment: float | None = Field(None, description="lidar2d: angle step, radians")
    beam_count: int | None = Field(None, description="lidar2d: number of beams", ge=1, le=100_000)
    range_min: float | None = Field(None, ge=0, le=1000)
    range_max: float | None = Field(None, gt=0, le=1000)
    T_base_laser: list[float] | None = Field(None, min_length=3, max_length=3)
    time_increment: float | None = Field(
        None, ge=-0.01, le=0.01,
        description="lidar2d: seconds between consecutive beams, as sensor_msgs/LaserScan (beam i at stamp + i *"
        " time_increment); the SLAM de-skews each scan's sweep by it. Default 0: unknown",
    )
    width: int | None = Field(None, description="depth: image width, pixels", ge=2, le=100_000)
    height: int | None = Field(None, description="depth: image height, pixels", ge=2, le=100_000)
    intrinsics: dict[str, float] | None = Field(None, description="depth: fx, fy, cx, cy at the depth resolution")
    R_camera_imu: list[float] | None = Field(
        None, min_length=9, max_length=9,
        description="depth: row-major 3x3 rotation taking the IMU samples' axes into the camera's (OpenCV x right,"
        " y down, z forward); default identity",
    )
    imu_accel_sign: Literal[-1, 1] | None = Field(
        None, description="depth: -1 when the accelerometer reads gravity (CoreMotion, iPhone; the default), 1 when it"
        " reads the specific force, +9.81 up at rest (Android, ROS)",
    )
    rate_hz: float | None = Field(None, gt=0, le=1000)
    config: dict[str, Any] | None = Field(None, description="pipeline config overrides (sections and fields)")
    token_ttl_s: float | None = Field(None, gt=0, le=10 * 365 * 86400, description="token lifetime, seconds")
    map: str | None = Field(
        None, description="the id of an earlier session whose map this one is created in (its token, or the admin's,"
        " in Authorization)",
    )
    map_mode: Literal["localize", "extend"] | None = Field(
        None, description="with map: localize in it (the default; the map is not changed) or extend it"
    )


MAX_SEQ_QUERY = 2**31 - 1  # the database's INTEGER: nothing comes after it anyway


def clamp_seq(seq: int) -> int:
    """A sequence number of a query (``after``, ``Last-Event-ID``) in [-1, 2**31 - 1]: SQLite refuses 64-bit+."""
    return max(-1, min(seq, MAX_SEQ_QUERY))


class SkipFrame(BaseModel):
    model_config = ConfigDict(extra="forbid")
    seq: int = Field(..., ge=0)


class SessionCreated(BaseModel):
    id: str
    token: str
    kind: str


class FrameAck(BaseModel):
    id: str
    seq: int
    sha256: str
    stored: bool


# The frame route reads its body itself (the content type picks the parser): its schema is declared by hand.
FRAME_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": {
                    "type": "object",
                    "required": ["seq", "stamp", "ranges"],
                    "properties": {
                        "seq": {"type": "integer", "minimum": 0, "maximum": 2**31 - 1},
                        "stamp": {"type": "number"},
                        "ranges": {"type": "array", "items": {"type": ["number", "null"]}},
                        "angles": {"type": "array", "items": {"type": "number"}},
                        "odom": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
                    },
                }
            },
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            "application/x-lidarslam-depth": {"schema": {"type": "string", "format": "binary"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["meta", "depth"],
                    "properties": {
                        "meta": {
                            "type": "string",
                            "description": "JSON: seq, stamp, intrinsics, pose, depth_scale, width, height,"
                            " imu {stamps [N] s, accel [[x, y, z]] m/s², gyro [[x, y, z]] rad/s}",
                        },
                        "depth": {"type": "string", "format": "binary"},
                        "confidence": {"type": "string", "format": "binary"},
                    },
                }
            },
        },
    }
}
