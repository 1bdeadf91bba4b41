"""A frame request's body to an upload: the content type picks the parser of :mod:`lidarslam.service.codec`,
then the frame is checked against its session's sensor (beam count, image size, intrinsics).

:func:`frame_body_limit` tells from the headers alone whether a session takes a frame of that content type and the
most bytes such a frame can hold, so that a body of another type, or longer than any valid frame, is refused before
any of it is read (:meth:`~lidarslam.service.api.access.Access.admit`).
"""

from __future__ import annotations

from typing import Any

from fastapi import Request
from starlette.concurrency import run_in_threadpool

from lidarslam.service import store
from lidarslam.service.codec import (
    DepthUpload,
    ScanUpload,
    UploadError,
    parse_depth_binary,
    parse_depth_parts,
    parse_scan_binary,
    parse_scan_json,
)
from lidarslam.service.depth_codec import DEPTH_HEADER, IMU_COUNT
from lidarslam.service.scan_codec import SCAN_HEADER
from lidarslam.service.security import BodyLimit
from lidarslam.service.settings import Limits
from lidarslam.service.upload_checks import MAX_IMU_SAMPLES, parse_json_bounded

# The content types a frame of each session kind is sent as (the first named in a 415).
FRAME_TYPES = {
    "lidar2d": ("application/json", "application/octet-stream"),
    "depth": ("multipart/form-data", "application/x-lidarslam-depth", "application/octet-stream"),
}
IMU_SAMPLE_BYTES = 56  # stamp, gyro and accelerometer: 7 float64


def media_type(content_type: str) -> str:
    """``application/json`` of ``Application/JSON; charset=utf-8``."""
    return content_type.split(";")[0].strip().lower()


def frame_body_limit(kind: str, content_type: str, limits: Limits) -> BodyLimit:
    """The most bytes a frame body of ``content_type`` to a ``kind`` session holds; UploadError 415 (field
    ``Content-Type``) for a type such sessions do not take. A 2D scan in LS2D: the header and the ranges and angles of
    ``max_beams`` (800 048 bytes); as JSON, ``max_json_body_bytes``; a depth frame in LSDP: the header, the largest
    image as float32 with its confidence, the most IMU samples (beyond ``max_body_bytes``, so that); multipart
    likewise ``max_body_bytes``."""
    ctype = media_type(content_type)
    accepted = FRAME_TYPES.get(kind, ())
    if ctype not in accepted:
        raise UploadError(f"{kind} frames are {' or '.join(accepted)}, not {ctype or 'none'!r}", 415,
                          "Content-Type")  # fmt: skip
    if kind == "lidar2d" and ctype == "application/octet-stream":
        most = SCAN_HEADER.size + 2 * 4 * limits.max_beams
        why = f" (an LS2D scan of {limits.max_beams} beams with their angles)"
    elif kind == "lidar2d":
        most = limits.max_json_body_bytes
        why = f" ({limits.max_json_values} values of {limits.json_value_bytes} bytes, the most a JSON scan holds)"
    elif ctype != "multipart/form-data":
        most = DEPTH_HEADER.size + 5 * limits.max_image_pixels + IMU_COUNT.size + IMU_SAMPLE_BYTES * MAX_IMU_SAMPLES
        why = f" (an LSDP frame of {limits.max_image_pixels} pixels, float32 with confidence and IMU samples)"
    else:
        most, why = limits.max_body_bytes, ""
    if most >= limits.max_body_bytes:
        most, why = limits.max_body_bytes, ""
    return BodyLimit(most, f"{kind} frame body as {ctype}", "body", why)


async def parse_upload(request: Request, info: store.SessionInfo, limits: Limits) -> ScanUpload | DepthUpload:
    """The frame in ``request``'s body for the session ``info``; UploadError (4xx) when it is not one."""
    ctype = media_type(request.headers.get("content-type", ""))
    frame_body_limit(info.kind, ctype, limits)  # 415 for a type the session does not take (already from the headers)
    parse = parse_scan_upload if info.kind == "lidar2d" else parse_depth_upload
    return await parse(request, ctype, info, limits)


async def parse_scan_upload(request: Request, ctype: str, info: store.SessionInfo, limits: Limits) -> ScanUpload:
    """A 2D scan as JSON or the LS2D binary layout, checked against the session's beams."""
    body = await request.body()
    if ctype == "application/json":
        # Off the event loop, and refused unparsed beyond a scan's values (ranges and angles of max_beams); a body too
        # long to hold only that many was refused from its headers (Limits.max_json_body_bytes).
        obj = await run_in_threadpool(parse_json_bounded, body, limits.max_json_values, "body")
        scan = await run_in_threadpool(parse_scan_json, obj, max_seq=limits.max_seq, max_beams=limits.max_beams)
    else:  # application/octet-stream (frame_body_limit)
        scan = parse_scan_binary(body, max_seq=limits.max_seq, max_beams=limits.max_beams)
    check_scan_against_session(scan, info.params)
    return scan


async def parse_depth_upload(request: Request, ctype: str, info: store.SessionInfo, limits: Limits) -> DepthUpload:
    """A depth frame in the LSDP binary layout or as multipart parts, checked against the session's camera."""
    if ctype == "multipart/form-data":
        frame = await parse_depth_multipart(request, limits)
    else:  # application/x-lidarslam-depth or application/octet-stream (frame_body_limit)
        frame = parse_depth_binary(await request.body(), max_seq=limits.max_seq, max_pixels=limits.max_image_pixels)
    check_depth_against_session(frame, info.params)
    return frame


async def parse_depth_multipart(request: Request, limits: Limits) -> DepthUpload:
    """A depth frame as the parts ``meta`` (JSON), ``depth`` (a file) and optionally ``confidence``."""
    try:
        form = await request.form(max_files=3, max_fields=3, max_part_size=limits.max_body_bytes)
    except Exception as err:  # malformed multipart bodies raise parser-specific errors
        raise UploadError(f"multipart body cannot be parsed: {err}", 400) from err
    try:
        meta, depth, conf = form.get("meta"), form.get("depth"), form.get("confidence")
        if meta is None or depth is None:
            raise UploadError("multipart depth frames need the parts 'meta' and 'depth'", 422)
        meta_raw = meta if isinstance(meta, str) else await meta.read()
        if isinstance(depth, str):
            raise UploadError("the 'depth' part must be a file (16-bit PNG or raw float32)", 422, "depth")
        depth_data = await depth.read()
        depth_type = (depth.content_type or "application/octet-stream").split(";")[0].strip().lower()
        conf_data = None if conf is None else (conf.encode() if isinstance(conf, str) else await conf.read())
        return await run_in_threadpool(
            parse_depth_parts,
            meta_raw,
            depth_data,
            depth_type,
            conf_data,
            max_seq=limits.max_seq,
            max_pixels=limits.max_image_pixels,
        )
    finally:
        await form.close()


def check_scan_against_session(scan: ScanUpload, params: dict[str, Any]) -> None:
    """A scan without its own angles must have as many ranges as the session's sensor has beams."""
    if scan.angles is not None:
        return
    n = len(params["angles"]) if "angles" in params else params.get("beam_count")
    if n is None:
        raise UploadError("this session has no beam angles: send 'angles' with every scan", 422, "angles")
    if scan.ranges.size != n:
        raise UploadError(f"scan has {scan.ranges.size} ranges but the session's sensor has {n} beams", 422, "ranges")


def check_depth_against_session(frame: DepthUpload, params: dict[str, Any]) -> None:
    """A depth frame without its own intrinsics needs the session's, at the same image size."""
    h, w = frame.depth.shape
    if frame.intrinsics is None:
        if "intrinsics" not in params:
            raise UploadError("no intrinsics: send them with the frame or when creating the session", 422, "intrinsics")
        if "width" in params and (params["width"], params["height"]) != (w, h):
            raise UploadError(
                f"frame is {w}x{h} but the session's intrinsics are for {params['width']}x{params['height']}",
                422,
                "depth",
            )
