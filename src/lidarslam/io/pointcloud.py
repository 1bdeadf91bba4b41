"""PLY and PCD point clouds: read and write (N, 3) points, optionally with normals and colours.

PLY: ``ascii`` and ``binary_little_endian`` / ``binary_big_endian`` vertex elements (other elements, such as
faces, are skipped when they come after the vertices). PCD: ``ascii`` and ``binary`` data (not
``binary_compressed``). Written files are binary little-endian PLY and binary PCD.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ReaderError, WriterError

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass(frozen=True, eq=False)
class PointCloud:
    """points (N, 3) float64 metres; normals (N, 3) or None; colors (N, 3) float in [0, 1] or None."""

    points: NDArray[np.float64]
    normals: NDArray[np.float64] | None = None
    colors: NDArray[np.float64] | None = None


def _check(points: NDArray[np.float64], path: Path) -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise WriterError(f"{path}: points must be (N, 3), got {points.shape}")


def write_ply(path: str | Path, points: NDArray[np.float64], *, normals: NDArray[np.float64] | None = None,
              colors: NDArray[np.float64] | None = None) -> None:
    """Binary little-endian PLY with float32 x y z (+ nx ny nz, + uchar red green blue)."""
    p = Path(path)
    pts = np.asarray(points, dtype=np.float64)
    _check(pts, p)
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
    names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment lidarslam", f"element vertex {len(pts)}"]
    header += [f"property {names[t]} {n}" for n, t in fields]
    header.append("end_header")
    try:
        with p.open("wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(data.tobytes())
    except OSError as err:
        raise WriterError(f"{p}: cannot write PLY: {err.strerror}") from err


#: one PLY element: its name, count and properties (name, numpy type code or "list")
_PlyElement = tuple[str, int, list[tuple[str, str]]]


def read_ply(path: str | Path) -> PointCloud:
    """Read the vertex element of a PLY file."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise ReaderError(f"{p}: cannot read PLY: {err.strerror}") from err
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0 or raw.find(b"\n", end) < 0:
        raise ReaderError(f"{p}: not a PLY file (no 'ply' magic or end_header)")
    fmt, elements = _ply_header(raw[:end].decode("ascii", errors="replace").splitlines(), p)
    body = raw[raw.index(b"\n", end) + 1:]
    if not elements or elements[0][0] != "vertex":
        raise ReaderError(f"{p}: the first PLY element must be 'vertex'")
    _, count, props = elements[0]
    names = [n for n, _ in props]
    if any(t == "list" for _, t in props) or not {"x", "y", "z"} <= set(names):
        raise ReaderError(f"{p}: vertex element needs scalar x, y, z properties")
    if fmt == "ascii":
        return _assemble(_ply_ascii_vertices(body, count, props, p), p)
    if fmt in ("binary_little_endian", "binary_big_endian"):
        return _assemble(_ply_binary_vertices(body, "<" if fmt == "binary_little_endian" else ">", count, props, p), p)
    raise ReaderError(f"{p}: unsupported PLY format '{fmt}'")


def _ply_header(lines: list[str], p: Path) -> tuple[str, list[_PlyElement]]:
    """The format word and the elements of a PLY header (its lines before end_header), errors naming the line."""
    fmt = ""
    elements: list[_PlyElement] = []
    for lineno, line in enumerate(lines, start=1):
        parts = line.split()
        if not parts:
            continue
        if parts[0] in ("format", "element", "property") and len(parts) < (2 if parts[0] == "format" else 3):
            raise ReaderError(f"{p}:{lineno}: incomplete PLY header line {line[:80]!r}")
        if parts[0] == "element" and not parts[2].isdigit():
            raise ReaderError(f"{p}:{lineno}: PLY element count {parts[2][:40]!r} is not a non-negative integer")
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property":
            if not elements:
                raise ReaderError(f"{p}:{lineno}: property before any element")
            elements[-1][2].append(_ply_property(parts, f"{p}:{lineno}"))
    return fmt, elements


def _ply_property(parts: list[str], where: str) -> tuple[str, str]:
    """(name, numpy type code or "list") of a ``property`` header line split into words."""
    if parts[1] == "list":
        return parts[-1], "list"
    if parts[1] in _PLY_TYPES:
        return parts[2], _PLY_TYPES[parts[1]]
    raise ReaderError(f"{where}: unknown PLY property type '{parts[1]}'")


def _ply_ascii_vertices(body: bytes, count: int, props: list[tuple[str, str]],
                        p: Path) -> dict[str, NDArray[np.float64]]:
    text = body.decode("ascii", errors="replace").split("\n")[:count]
    try:
        table = np.array([[float(v) for v in line.split()[: len(props)]] for line in text], dtype=np.float64)
    except ValueError as err:
        raise ReaderError(f"{p}: non-numeric vertex value: {err}") from err
    if table.shape != (count, len(props)):
        raise ReaderError(f"{p}: expected {count} vertices of {len(props)} values, got {table.shape}")
    return {n: table[:, i] for i, (n, _) in enumerate(props)}


def _ply_binary_vertices(body: bytes, order: str, count: int, props: list[tuple[str, str]],
                         p: Path) -> dict[str, NDArray[np.float64]]:
    names = [n for n, _ in props]
    if len(set(names)) != len(names):
        raise ReaderError(f"{p}: vertex element repeats a property name ({', '.join(names)})")
    dtype = np.dtype([(n, order + t) for n, t in props])
    if len(body) < dtype.itemsize * count:
        raise ReaderError(f"{p}: truncated: {count} vertices need {dtype.itemsize * count} bytes, got {len(body)}")
    arr = np.frombuffer(body, dtype=dtype, count=count)
    return {n: arr[n].astype(np.float64) for n in names}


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
    """Binary PCD v0.7 with float32 x y z."""
    p = Path(path)
    pts = np.asarray(points, dtype=np.float64)
    _check(pts, p)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
        f"COUNT 1 1 1\nWIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA binary\n"
    )
    try:
        with p.open("wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(pts.astype("<f4").tobytes())
    except OSError as err:
        raise WriterError(f"{p}: cannot write PCD: {err.strerror}") from err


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
