"""Frame upload formats: parse and validate what clients send, and the compact binary layouts stored in the database.

2D scans are in :mod:`lidarslam.service.scan_codec` (layout ``ls2d-v1``), depth frames in
:mod:`lidarslam.service.depth_codec` (layout ``lsdp-v1``), what both share in :mod:`lidarslam.service.upload_checks`.
This module gathers their public names: the import path the API, the worker's pipelines and the clients use.
"""

from __future__ import annotations

from lidarslam.service.depth_codec import (
    DEPTH_ENCODING,
    DEPTH_HEADER,
    DEPTH_MAGIC,
    DepthUpload,
    ImuChunk,
    decode_depth,
    parse_depth_binary,
    parse_depth_parts,
)
from lidarslam.service.scan_codec import (
    SCAN_ENCODING,
    SCAN_HEADER,
    SCAN_MAGIC,
    ScanUpload,
    decode_scan,
    parse_scan_binary,
    parse_scan_json,
)
from lidarslam.service.upload_checks import (
    MAX_ABS_RANGE_M,
    UploadError,
    check_finite,
    check_intrinsics,
    check_rotation_matrix,
)

__all__ = [
    "DEPTH_ENCODING",
    "DEPTH_HEADER",
    "DEPTH_MAGIC",
    "MAX_ABS_RANGE_M",
    "SCAN_ENCODING",
    "SCAN_HEADER",
    "SCAN_MAGIC",
    "DepthUpload",
    "ImuChunk",
    "ScanUpload",
    "UploadError",
    "check_finite",
    "check_intrinsics",
    "check_rotation_matrix",
    "decode_depth",
    "decode_scan",
    "parse_depth_binary",
    "parse_depth_parts",
    "parse_scan_binary",
    "parse_scan_json",
]
