"""The project's exceptions: one root, one subclass per subpackage.

Every error says what was wrong and where (file and line, field, frame index).
The CLI turns a :class:`LidarSlamError` into one line and exit code 1.
"""

from __future__ import annotations


class LidarSlamError(Exception):
    """Root of every error lidarslam raises on purpose."""


class GeometryError(LidarSlamError):
    """Invalid poses, transforms or alignments."""


class ScanError(LidarSlamError):
    """A 2D scan that cannot be used (empty, mismatched lengths, too few points)."""


class MatchError(LidarSlamError):
    """A scan matcher given unusable input or an unknown method."""


class ReaderError(LidarSlamError):
    """A file that cannot be read: names the file and the line, frame or field."""


class WriterError(LidarSlamError):
    """An output that cannot be written."""


class EvalError(LidarSlamError):
    """Metrics that cannot be computed (nothing to compare, stamps that match nothing)."""


class SlamError(LidarSlamError):
    """The 2D SLAM pipeline given unusable input."""


class DepthError(LidarSlamError):
    """The 3D depth mapper given unusable input."""


class ConfigError(LidarSlamError):
    """A configuration file or value that is invalid."""


class ServiceError(LidarSlamError):
    """The mapping service: storage, worker, client."""
