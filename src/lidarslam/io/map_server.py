"""ROS ``map_server`` occupancy maps: a PGM (or PNG) image plus a YAML description, as nav2 and rviz load them.

The image's first row is the map's top (largest y); ``origin`` is the pose of the lower-left pixel's
corner. Trinary mode: occupied cells (p > occupied_thresh) are 0 (black), free cells (p < free_thresh)
254 (white), unknown 205. With ``negate: 0`` map_server reads p = (255 - value) / 255.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ReaderError, WriterError

OCCUPIED, FREE, UNKNOWN = 0, 254, 205


@dataclass(frozen=True)
class MapImage:
    """image: (H, W) uint8 as stored (row 0 = top); resolution m/pixel; origin (x, y, yaw) of the lower-left corner."""

    image: NDArray[np.uint8]
    resolution_m: float
    origin: tuple[float, float, float]
    occupied_thresh: float
    free_thresh: float
    negate: int = 0
    mode: str = "trinary"


def trinary_image(
    probabilities: NDArray[np.float64],
    observed: NDArray[np.bool_] | None = None,
    *,
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.196,
) -> NDArray[np.uint8]:
    """(H, W) probabilities (row = y up) to a trinary image with row 0 at the top."""
    p = np.asarray(probabilities, dtype=np.float64)
    img = np.full(p.shape, UNKNOWN, dtype=np.uint8)
    seen = np.ones(p.shape, dtype=bool) if observed is None else np.asarray(observed, dtype=bool)
    img[seen & (p > occupied_thresh)] = OCCUPIED
    img[seen & (p < free_thresh)] = FREE
    return np.ascontiguousarray(img[::-1])


def write_map_server(
    path_yaml: str | Path,
    probabilities: NDArray[np.float64],
    resolution_m: float,
    origin_xy: tuple[float, float],
    *,
    observed: NDArray[np.bool_] | None = None,
    image_format: str = "pgm",
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.196,
) -> Path:
    """Write ``<name>.pgm`` (or ``.png``) and the YAML beside it; returns the image path."""
    y = Path(path_yaml)
    if image_format not in ("pgm", "png"):
        raise WriterError(f"{y}: map image format must be pgm or png, got {image_format!r}")
    if resolution_m <= 0:
        raise WriterError(f"{y}: resolution must be positive, got {resolution_m}")
    img = trinary_image(probabilities, observed, occupied_thresh=occupied_thresh, free_thresh=free_thresh)
    image_path = y.with_suffix(f".{image_format}")
    try:
        if image_format == "pgm":
            write_pgm(image_path, img)
        else:
            write_png(image_path, img)
        y.write_text(
            f"image: {image_path.name}\n"
            f"resolution: {resolution_m:.6f}\n"
            f"origin: [{origin_xy[0]:.6f}, {origin_xy[1]:.6f}, 0.0]\n"
            "negate: 0\n"
            f"occupied_thresh: {occupied_thresh}\n"
            f"free_thresh: {free_thresh}\n"
            "mode: trinary\n",
            encoding="utf-8",
        )
    except OSError as err:
        raise WriterError(f"{y}: cannot write map: {err.strerror}") from err
    return image_path


def write_pgm(path: str | Path, image: NDArray[np.uint8]) -> None:
    """Binary (P5) 8-bit PGM of an (H, W) image (Pillow)."""
    _write_greyscale(path, image, "PGM", "PPM")


def write_png(path: str | Path, image: NDArray[np.uint8]) -> None:
    """8-bit greyscale PNG of an (H, W) image (Pillow)."""
    _write_greyscale(path, image, "PNG", "PNG")


def _write_greyscale(path: str | Path, image: NDArray[np.uint8], what: str, pillow_format: str) -> None:
    from PIL import Image

    img = np.ascontiguousarray(image, dtype=np.uint8)
    if img.ndim != 2:
        raise WriterError(f"{path}: {what} image must be 2D, got shape {img.shape}")
    try:
        Image.fromarray(img).save(str(path), format=pillow_format)  # (H, W) uint8 is Pillow's mode L
    except OSError as err:
        raise WriterError(f"{path}: cannot write {what}: {err.strerror or err}") from err


def read_pgm(path: str | Path) -> NDArray[np.uint8]:
    """An 8-bit greyscale PGM (binary P5 or plain P2; Pillow) as (H, W) uint8, row 0 the top."""
    return _read_greyscale(Path(path), "PGM", "PPM")


def _read_greyscale(p: Path, what: str, pillow_format: str | None) -> NDArray[np.uint8]:
    """(H, W) uint8 of an image in one Pillow format (None: any, converted to grey); a missing, broken or (PGM) not
    8-bit greyscale one is a ReaderError."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(p, formats=None if pillow_format is None else [pillow_format]) as img:
            if pillow_format == "PPM" and img.mode != "L":  # P6 colour, P4 bitmaps, 16-bit PGM
                raise ReaderError(f"{p}: only 8-bit greyscale PGM (P5 or P2, maxval <= 255) is supported, "
                                  f"got a {img.mode} image")
            return np.array(img.convert("L"), dtype=np.uint8)
    except FileNotFoundError as err:
        raise ReaderError(f"{p}: cannot read {what}: no such file") from err
    except UnidentifiedImageError as err:
        raise ReaderError(f"{p}: not a {what} file") from err
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as err:  # truncated, a broken header
        raise ReaderError(f"{p}: truncated or broken {what}: {err}") from err


def read_map_server(path_yaml: str | Path) -> MapImage:
    """Read a map_server YAML (the flat keys it writes) and its image."""
    y = Path(path_yaml)
    try:
        lines = y.read_text(encoding="utf-8").splitlines()
    except OSError as err:
        raise ReaderError(f"{y}: cannot read map YAML: {err.strerror}") from err
    meta: dict[str, str] = {}
    for lineno, line in enumerate(lines, start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        if ":" not in line:
            raise ReaderError(f"{y}:{lineno}: expected 'key: value'")
        key, value = line.split(":", 1)
        meta[key.strip()] = value.strip()
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise ReaderError(f"{y}: map YAML lacks {key!r}")
    origin = [float(v) for v in meta["origin"].strip("[]").split(",")]
    image_path = y.parent / meta["image"]
    if image_path.suffix.lower() == ".pgm":
        image = read_pgm(image_path)
    else:
        image = _read_greyscale(image_path, "map image", None)  # PNG, or whatever else Pillow reads
    return MapImage(
        image=image,
        resolution_m=float(meta["resolution"]),
        origin=(origin[0], origin[1], origin[2] if len(origin) > 2 else 0.0),
        occupied_thresh=float(meta.get("occupied_thresh", 0.65)),
        free_thresh=float(meta.get("free_thresh", 0.196)),
        negate=int(meta.get("negate", 0)),
        mode=meta.get("mode", "trinary"),
    )
