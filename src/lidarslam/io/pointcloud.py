"""PLY and PCD point clouds: read and write (N, 3) points, optionally with normals and colours.

PLY through plyfile: the ``vertex`` element of ``ascii``, ``binary_little_endian`` and ``binary_big_endian``
files (other elements, such as faces, are read and dropped); written as binary little-endian with float32
x y z, as Open3D, CloudCompare and PCL read it. PCD: ``ascii`` and ``binary`` data read (not
``binary_compressed``); written binary by Open3D.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from plyfile import PlyData, PlyElement, PlyElementParseError, PlyHeaderParseError, PlyListProperty

from lidarslam.errors import ReaderError, WriterError


@dataclass(frozen=True, eq=False)
class PointCloud:
    """points (N, 3) float64 metres; normals (N, 3) or None; colors (N, 3) float in [0, 1] or None."""

    points: NDArray[np.float64]
    normals: NDArray[np.float64] | None = None
    colors: NDArray[np.float64] | None = None


def _check(points: NDArray[np.float64], path: Path) -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise WriterError(f"{path}: points must be (N, 3), got {points.shape}")


def ply_cloud(points: NDArray[np.float64], *, normals: NDArray[np.float64] | None = None,
              colors: NDArray[np.float64] | None = None, comment: str = "lidarslam") -> PlyData:
    """A binary little-endian PLY (plyfile) of one vertex element: float32 x y z (+ nx ny nz, + uchar red green blue).

    points (N, 3) metres; normals (N, 3); colors (N, 3) in [0, 1]. Write it with ``.write(path_or_binary_stream)``.
    """
    pts = np.asarray(points, dtype=np.float64)
    fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(len(pts), dtype=fields)
    data["x"], data["y"], data["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if normals is not None:
        n = np.asarray(normals)
        data["nx"], data["ny"], data["nz"] = n[:, 0], n[:, 1], n[:, 2]
    if colors is not None:
        c = np.clip(np.asarray(colors) * 255.0, 0, 255).round().astype(np.uint8)
        data["red"], data["green"], data["blue"] = c[:, 0], c[:, 1], c[:, 2]
    return PlyData([PlyElement.describe(data, "vertex")], byte_order="<", comments=[comment])


def write_ply(path: str | Path, points: NDArray[np.float64], *, normals: NDArray[np.float64] | None = None,
              colors: NDArray[np.float64] | None = None) -> None:
    """Binary little-endian PLY with float32 x y z (+ nx ny nz, + uchar red green blue), as :func:`ply_cloud`."""
    p = Path(path)
    pts = np.asarray(points, dtype=np.float64)
    _check(pts, p)
    ply = ply_cloud(pts, normals=normals, colors=colors)
    try:
        with p.open("wb") as fh:
            ply.write(fh)
    except OSError as err:
        raise WriterError(f"{p}: cannot write PLY: {err.strerror}") from err


def read_ply(path: str | Path) -> PointCloud:
    """The vertex element of an ascii or binary PLY file (plyfile); other elements, such as faces, are dropped."""
    p = Path(path)
    try:
        rows, size = _ply_rows_declared(p), p.stat().st_size
        if rows > size:
            raise ReaderError(f"{p}: truncated PLY: its header declares {rows} rows, more than its {size} bytes hold")
        ply = PlyData.read(str(p))  # binary vertices are memory-mapped, not parsed row by row
    except OSError as err:
        raise ReaderError(f"{p}: cannot read PLY: {err.strerror or err}") from err
    except PlyHeaderParseError as err:
        raise ReaderError(f"{p}: not a PLY file, or a broken PLY header: {err}") from err
    except PlyElementParseError as err:
        raise ReaderError(f"{p}: truncated or malformed PLY data: {err}") from err
    except (ValueError, OverflowError, MemoryError) as err:  # e.g. two properties of one name
        raise ReaderError(f"{p}: unreadable PLY: {err}") from err
    if "vertex" not in ply:
        raise ReaderError(f"{p}: PLY file has no 'vertex' element")
    vertex = ply["vertex"]
    scalars = [prop.name for prop in vertex.properties if not isinstance(prop, PlyListProperty)]
    if not {"x", "y", "z"} <= set(scalars):
        raise ReaderError(f"{p}: vertex element needs scalar x, y, z properties")
    return _assemble({name: np.asarray(vertex[name], dtype=np.float64) for name in scalars}, p)


def _ply_rows_declared(p: Path) -> int:
    """The rows of all elements a PLY header declares (in its first 64 KiB). plyfile allocates an element's rows
    before it reads them, faces as Python objects: a count the file cannot hold is refused before that."""
    with p.open("rb") as fh:
        head = fh.read(65536).split(b"end_header", 1)[0]
    rows = 0
    for line in head.splitlines():
        words = line.split()
        if len(words) == 3 and words[0] == b"element":
            try:
                rows += max(int(words[2]), 0)
            except ValueError:
                continue  # plyfile names the bad line
    return rows


def _assemble(cols: dict[str, NDArray[np.float64]], p: Path) -> PointCloud:
    points = np.column_stack([cols["x"], cols["y"], cols["z"]])
    if not np.all(np.isfinite(points)):
        raise ReaderError(f"{p}: NaN or inf in point coordinates")
    normals = np.column_stack([cols[k] for k in ("nx", "ny", "nz")]) if {"nx", "ny", "nz"} <= set(cols) else None
    colors = None
    if {"red", "green", "blue"} <= set(cols):
        colors = np.column_stack([cols[k] for k in ("red", "green", "blue")]) / 255.0
    return PointCloud(points, normals, colors)


def write_pcd(path: str | Path, points: NDArray[np.float64]) -> None:
    """Binary PCD v0.7 with float32 x y z (Open3D, as PCL reads it)."""
    import open3d as o3d

    p = Path(path)
    pts = np.asarray(points, dtype=np.float64)
    _check(pts, p)
    try:
        p.open("wb").close()  # Open3D only answers False: let the OS say why a path cannot be written
    except OSError as err:
        raise WriterError(f"{p}: cannot write PCD: {err.strerror}") from err
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if not o3d.io.write_point_cloud(str(p), cloud, write_ascii=False):  # type: ignore[arg-type]
        raise WriterError(f"{p}: Open3D could not write the point cloud")


def read_pcd(path: str | Path) -> PointCloud:
    """Read x, y, z (and normal_x.. if present) of an ascii or binary PCD."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise ReaderError(f"{p}: cannot read PCD: {err.strerror}") from err
    header, pos = _pcd_header(raw, p)
    fields, dtype, n = _pcd_layout(header, p)
    mode = header["DATA"][0]
    if mode == "ascii":
        cols = _pcd_ascii_columns(raw[pos:], fields, n, p)
    elif mode == "binary":
        if len(raw) - pos < dtype.itemsize * n:
            raise ReaderError(f"{p}: truncated binary PCD")
        arr = np.frombuffer(raw[pos:], dtype=dtype, count=n)
        cols = {f: arr[f].astype(np.float64) for f in fields}
    else:
        raise ReaderError(f"{p}: unsupported PCD DATA mode '{mode}'")
    if not {"x", "y", "z"} <= set(cols):
        raise ReaderError(f"{p}: PCD needs x, y, z fields")
    cols.update({k: cols[f"normal_{k[1]}"] for k in ("nx", "ny", "nz") if f"normal_{k[1]}" in cols})
    finite = np.all(np.isfinite(np.column_stack([cols["x"], cols["y"], cols["z"]])), axis=1)
    cols = {k: v[finite] for k, v in cols.items()}  # PCD marks missing points with NaN
    return _assemble(cols, p)


def _pcd_header(raw: bytes, p: Path) -> tuple[dict[str, list[str]], int]:
    """The header's entries (key upper case -> words) up to DATA, and the offset of the data after it."""
    header: dict[str, list[str]] = {}
    pos = 0
    while pos < len(raw):
        nl = raw.find(b"\n", pos)
        if nl < 0:
            raise ReaderError(f"{p}: PCD header has no DATA line")
        line = raw[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE", "POINTS", "DATA"):
        if key not in header:
            raise ReaderError(f"{p}: PCD header lacks {key}")
    return header, pos


def _pcd_layout(header: dict[str, list[str]], p: Path) -> tuple[list[str], np.dtype[np.void], int]:
    """The field names, the record dtype (little-endian) and the point count the header declares, checked."""
    fields = header["FIELDS"]
    counts = header.get("COUNT", ["1"] * len(fields))
    if any(c != "1" for c in counts):
        raise ReaderError(f"{p}: PCD fields with COUNT other than 1 are not supported (COUNT {' '.join(counts)[:80]})")
    if len(header["POINTS"]) != 1 or not header["POINTS"][0].isdigit() or len(header["DATA"]) != 1:
        raise ReaderError(f"{p}: PCD POINTS must be one non-negative integer and DATA one word")
    n = int(header["POINTS"][0])
    kind = {"F": "f", "I": "i", "U": "u"}
    types = {("f", "4"), ("f", "8")} | {(k, s) for k in "iu" for s in "1248"}
    layout = list(zip(fields, header["SIZE"], [kind.get(t, "?") for t in header["TYPE"]], strict=False))
    lengths = {len(fields), len(header["SIZE"]), len(header["TYPE"]), len(counts)}
    if len(lengths) != 1 or len(set(fields)) != len(fields):
        raise ReaderError(f"{p}: PCD FIELDS, SIZE, TYPE and COUNT must list the same number of distinct fields")
    if any((t, s) not in types for _, s, t in layout):
        raise ReaderError(f"{p}: PCD field types {header['TYPE']} of sizes {header['SIZE']} are not supported")
    return fields, np.dtype([(f, "<" + t + s) for f, s, t in layout]), n


def _pcd_ascii_columns(data: bytes, fields: list[str], n: int, p: Path) -> dict[str, NDArray[np.float64]]:
    text = data.decode("ascii", errors="replace").split("\n")[:n]
    try:
        table = np.array([[float(v) for v in line.split()] for line in text if line.strip()], dtype=np.float64)
    except ValueError as err:
        raise ReaderError(f"{p}: non-numeric PCD value: {err}") from err
    if table.shape != (n, len(fields)):
        raise ReaderError(f"{p}: expected {n} points of {len(fields)} fields, got {table.shape}")
    return {f: table[:, i] for i, f in enumerate(fields)}


def read_points(path: str | Path) -> PointCloud:
    """PLY or PCD by suffix."""
    p = Path(path)
    readers = {".ply": read_ply, ".pcd": read_pcd}
    reader = readers.get(p.suffix.lower())
    if reader is None:
        raise ReaderError(f"{p}: unknown point cloud format (expected .ply or .pcd)")
    return reader(p)


def write_points(path: str | Path, points: NDArray[np.float64]) -> None:
    """PLY or PCD by suffix."""
    p = Path(path)
    if p.suffix.lower() == ".pcd":
        write_pcd(p, points)
    elif p.suffix.lower() == ".ply":
        write_ply(p, points)
    else:
        raise WriterError(f"{p}: unknown point cloud format (expected .ply or .pcd)")
