"""A frame request's body to an upload: the content type picks the parser of :mod:`lidarslam.service.codec`,
then the frame is checked against its session's sensor (beam count, image size, intrinsics)."""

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
from lidarslam.service.settings import Limits
from lidarslam.service.upload_checks import parse_json_bounded


async def parse_upload(request: Request, info: store.SessionInfo, limits: Limits) -> ScanUpload | DepthUpload:
    """The frame in ``request``'s body for the session ``info``; UploadError (4xx) when it is not one."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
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
    elif ctype == "application/octet-stream":
        scan = parse_scan_binary(body, max_seq=limits.max_seq, max_beams=limits.max_beams)
    else:
        raise UploadError(
            f"lidar2d frames are application/json or application/octet-stream, not {ctype or 'none'!r}",
            415,
        )
    check_scan_against_session(scan, info.params)
    return scan


async def parse_depth_upload(request: Request, ctype: str, info: store.SessionInfo, limits: Limits) -> DepthUpload:
    """A depth frame in the LSDP binary layout or as multipart parts, checked against the session's camera."""
    if ctype in ("application/x-lidarslam-depth", "application/octet-stream"):
        frame = parse_depth_binary(await request.body(), max_seq=limits.max_seq, max_pixels=limits.max_image_pixels)
    elif ctype == "multipart/form-data":
        frame = await parse_depth_multipart(request, limits)
    else:
        raise UploadError(
            f"depth frames are multipart/form-data or application/x-lidarslam-depth, not {ctype or 'none'!r}",
            415,
        )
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
