"""PCD and PLY point files in numpy: the header parsed, the body read as one structured array.

Our own readers rather than Open3D's: the vehicle install then needs no Open3D (~900 MB with what it
pulls in), and a header is checked against the file's size before anything is allocated, so a
230-byte file that claims 1e8 points is an error at once, not gigabytes of memory.

Supported: PCD v0.7 ``DATA ascii`` and ``DATA binary`` (``binary_compressed`` is refused with a
message: re-save it uncompressed), PLY ``ascii``, ``binary_little_endian`` and ``binary_big_endian``
whose vertex element comes first. Fields: x, y, z and the intensity (``intensity_field``: the first of INTENSITY_FIELDS present).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import SnowloError

# the intensity field, by priority: a calibrated reflectivity first, where a driver publishes it beside a raw return
# strength (ouster_ros: "intensity" is the signal photon count, which falls with range squared, so 1 % of its
# brightest return, the paper's mask, drops most far points; "reflectivity" is calibrated, as the mask assumes)
INTENSITY_FIELDS = ("reflectivity", "reflectance", "intensity", "intensities", "scalar_intensity", "signal")
# per-point time, by driver: Velodyne "time" (s relative to the header stamp), Ouster "t" (ns since the scan's start),
# Livox / Hesai "timestamp" (ns or s, often absolute), "time_stamp", "offset_time" (ns); the unit is found by deskew.py
TIME_FIELDS = ("time", "t", "timestamp", "time_stamp", "offset_time")
MAX_HEADER_BYTES = 1 << 16

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
              ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}  # fmt: skip
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
              "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
              "double": "f8", "float64": "f8"}  # fmt: skip


class PointFileError(SnowloError, ValueError):
    """A PCD / PLY file that cannot be read; the message names the file and the problem."""


def intensity_field(names) -> str | None:
    """The field of ``names`` that holds the intensity: the first of INTENSITY_FIELDS present (any case), or None."""
    by_name = {n.lower(): n for n in reversed(list(names))}  # the first of names that differ only in case
    return next((by_name[f] for f in INTENSITY_FIELDS if f in by_name), None)


def time_field(names) -> str | None:
    """The field of ``names`` that holds each point's time: the first of TIME_FIELDS present (any case), or None."""
    by_name = {n.lower(): n for n in reversed(list(names))}
    return next((by_name[f] for f in TIME_FIELDS if f in by_name), None)


def read_point_file(path: Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, str | None]:
    """(N, 3) float32 points, (N,) float32 intensity, (N,) float64 per-point time as stored (each None without its
    field) and the time's field name."""
    raw = path.read_bytes()
    records = _read_pcd(path, raw) if path.suffix.lower() == ".pcd" else _read_ply(path, raw)
    names = records.dtype.names or ()
    missing = [axis for axis in "xyz" if axis not in names]
    if missing:
        raise PointFileError(f"{path}: no {', '.join(missing)} field (fields: {', '.join(names)})")
    field, clock = intensity_field(names), time_field(names)
    for name in ("x", "y", "z", field, clock):
        if name is not None and records.dtype[name].shape:
            raise PointFileError(f"{path}: field {name!r} has {records.dtype[name].shape} values per point; it must have one")
    xyz = np.stack([records[axis].astype(np.float32) for axis in "xyz"], axis=1)
    return xyz, (records[field].astype(np.float32) if field else None), (records[clock].astype(np.float64) if clock else None), clock


POINT_FILE_SUFFIXES = (".ply", ".pcd")


def point_file_bytes(suffix: str, xyz: np.ndarray, intensity: np.ndarray) -> bytes:
    """x, y, z, intensity (float32) as a binary little-endian PLY or a binary PCD v0.7, by ``suffix``: the files
    Open3D, CloudCompare and PCL open, and this module reads back."""
    records = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    records["x"], records["y"], records["z"], records["intensity"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity
    if suffix.lower() == ".ply":
        header = (
            "ply\nformat binary_little_endian 1.0\n"
            f"element vertex {len(records)}\n"
            "property float x\nproperty float y\nproperty float z\nproperty float intensity\nend_header\n"
        )
    elif suffix.lower() == ".pcd":
        header = (
            "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
            f"COUNT 1 1 1 1\nWIDTH {len(records)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(records)}\nDATA binary\n"
        )
    else:
        raise ValueError(f"point files are {' or '.join(POINT_FILE_SUFFIXES)}, not {suffix!r}")
    return header.encode("ascii") + records.tobytes()


def _header(path: Path, raw: bytes, end_marker: bytes) -> tuple[list[list[str]], int]:
    """Header lines (split) up to and including the line that starts with ``end_marker``; body offset."""
    lines, offset = [], 0
    while offset < min(len(raw), MAX_HEADER_BYTES):
        stop = raw.find(b"\n", offset)
        if stop < 0:
            break
        line = raw[offset:stop].decode("ascii", errors="replace").strip()
        offset = stop + 1
        if line and not line.startswith(("#", "comment", "obj_info")):
            lines.append(line.split())
            if line.startswith(end_marker.decode()):
                return lines, offset
    raise PointFileError(f"{path}: no complete header (no {end_marker.decode()!r} line in the first {MAX_HEADER_BYTES} bytes)")


def _count(path: Path, text: str, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise PointFileError(f"{path}: {what} {text!r} is not a whole number") from None
    if value < 0:
        raise PointFileError(f"{path}: {what} {value} is negative")
    return value


def _body(path: Path, raw: bytes, offset: int, dtype: np.dtype, count: int, ascii_body: bool, what: str) -> np.ndarray:
    """``count`` records of ``dtype``; the claimed size is checked against the file before reading."""
    body = raw[offset:]
    if count == 0:
        return np.empty(0, dtype)
    if ascii_body:
        held = body.count(b"\n") + 1
        if count > held:  # checked against the file before anything is allocated, as binary bodies are
            raise PointFileError(f"{path}: header says {count} {what}, the file holds {held} text rows at most")
        rows = [row.decode("ascii", errors="replace") for row in body.split(b"\n", count)[:count]]
        if len(rows) < count or (count and not rows[-1].strip()):
            raise PointFileError(f"{path}: header says {count} {what}, the file holds fewer text rows")
        try:
            table = np.loadtxt(rows, dtype=np.float64, ndmin=2, usecols=range(len(dtype.names)))
        except ValueError as exc:
            raise PointFileError(f"{path}: a text row cannot be read ({exc})") from None
        out = np.empty(count, dtype)
        for i, name in enumerate(dtype.names):
            out[name] = table[:, i]
        return out
    need = count * dtype.itemsize
    if len(body) < need:
        held = len(body) // dtype.itemsize if dtype.itemsize else 0
        raise PointFileError(f"{path}: header says {count} {what} ({need} bytes), the file holds {held} ({len(body)} bytes)")
    return np.frombuffer(body, dtype=dtype, count=count)


def _read_pcd(path: Path, raw: bytes) -> np.ndarray:
    lines, offset = _header(path, raw, b"DATA")
    header = {line[0].upper(): line[1:] for line in lines}
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in header:
            raise PointFileError(f"{path}: PCD header has no {key} line")
    fields, sizes, types = header["FIELDS"], header["SIZE"], header["TYPE"]
    counts = header.get("COUNT", ["1"] * len(fields))
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise PointFileError(f"{path}: PCD FIELDS, SIZE, TYPE and COUNT differ in length")
    columns = []
    for name, size, kind, count in zip(fields, sizes, types, counts):
        code = _PCD_TYPES.get((kind.upper(), _count(path, size, "SIZE")))
        if code is None:
            raise PointFileError(f"{path}: PCD field {name!r} has an unknown type {kind}{size}")
        label, n = (name if name != "_" else f"_pad{len(columns)}"), _count(path, count, "COUNT")
        columns.append((label, "<" + code, (n,)) if n != 1 else (label, "<" + code))
    dtype = _dtype(path, columns)
    if "POINTS" in header:
        points = _count(path, header["POINTS"][0], "POINTS")
    else:
        width, height = (header.get(k, ["1"])[0] for k in ("WIDTH", "HEIGHT"))
        points = _count(path, width, "WIDTH") * _count(path, height, "HEIGHT")
    data = header["DATA"][0].lower() if header["DATA"] else ""
    if data == "binary_compressed":
        raise PointFileError(f"{path}: PCD 'binary_compressed' is not supported; save it as 'binary' or 'ascii'")
    if data not in ("ascii", "binary"):
        raise PointFileError(f"{path}: unknown PCD DATA {data!r} (ascii or binary)")
    if data == "ascii" and any(dtype[name].shape for name in dtype.names):
        raise PointFileError(f"{path}: ascii PCD fields with COUNT > 1 are not supported")
    return _body(path, raw, offset, dtype, points, data == "ascii", "points")


def _read_ply(path: Path, raw: bytes) -> np.ndarray:
    if not raw.startswith(b"ply"):
        raise PointFileError(f"{path}: not a PLY file (it does not start with 'ply')")
    lines, offset = _header(path, raw, b"end_header")
    fmt = next((line[1] for line in lines if line[0] == "format" and len(line) > 1), None)
    order = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "<"}.get(fmt or "")
    if order is None:
        raise PointFileError(f"{path}: unknown PLY format {fmt!r}")
    elements = [line for line in lines if line[0] == "element"]
    if not elements or elements[0][1:2] != ["vertex"] or len(elements[0]) < 3:
        raise PointFileError(f"{path}: the first PLY element must be 'element vertex N'")
    vertices = _count(path, elements[0][2], "vertex count")
    columns, in_vertex = [], False
    for line in lines:
        if line[0] == "element":
            in_vertex = line[1] == "vertex"
        elif line[0] == "property" and in_vertex:
            if len(line) < 3 or line[1] == "list":
                raise PointFileError(f"{path}: vertex property {' '.join(line[1:])!r} is not supported (lists are not)")
            code = _PLY_TYPES.get(line[1])
            if code is None:
                raise PointFileError(f"{path}: vertex property {line[2]!r} has an unknown type {line[1]!r}")
            columns.append((line[2], order + code))
    if not columns:
        raise PointFileError(f"{path}: the vertex element has no properties")
    return _body(path, raw, offset, _dtype(path, columns), vertices, fmt == "ascii", "vertices")


def _dtype(path: Path, columns: list) -> np.dtype:
    try:
        return np.dtype(columns)
    except (ValueError, TypeError) as exc:  # e.g. a field named twice
        raise PointFileError(f"{path}: its fields cannot be laid out ({exc})") from None
