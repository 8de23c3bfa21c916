"""Scans in: KITTI .bin, nuScenes .pcd.bin, .pcd, .ply, .npy, folders of them in natural order (docs/design.md, "Poses and files")."""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import SnowloError
from .pointfiles import PointFileError, read_point_file

SCAN_SUFFIXES = (".bin", ".pcd", ".ply", ".npy")


class ScanError(SnowloError, ValueError):
    """A scan file that cannot be read; the message names the file and the problem."""


@dataclass
class Scan:
    """One LiDAR sweep in the sensor frame. ``intensity`` is None when the file has no such field."""

    xyz: np.ndarray  # (N, 3) float32
    intensity: np.ndarray | None = None  # (N,) float32, any scale (KITTI 0..1, Velodyne 0..255)
    name: str = "scan"
    # (N,) float64 each point's time as the file or message stores it (any unit, relative or absolute: deskew.py
    # finds which), or None where it has no time field
    time: np.ndarray | None = None
    time_field: str | None = None  # the field it came from

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, dtype=np.float32)
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise ScanError(f"{self.name}: points must be (N, 3), got shape {self.xyz.shape}")
        if self.intensity is not None:
            self.intensity = np.asarray(self.intensity, dtype=np.float32).reshape(-1)
            if len(self.intensity) != len(self.xyz):
                raise ScanError(f"{self.name}: {len(self.intensity)} intensities for {len(self.xyz)} points")
        if self.time is not None:
            self.time = np.asarray(self.time, dtype=np.float64).reshape(-1)
            if len(self.time) != len(self.xyz):
                raise ScanError(f"{self.name}: {len(self.time)} point times for {len(self.xyz)} points")


def as_scan(scan, name: str = "scan") -> Scan:
    """A Scan as it is, or one from an (N, 3) xyz or (N, 4) xyz + intensity array (what a driver callback holds)."""
    if isinstance(scan, Scan):
        return scan
    points = np.asarray(scan)
    if points.ndim != 2 or points.shape[1] not in (3, 4) or not np.issubdtype(points.dtype, np.number):
        raise ScanError(f"{name}: a scan is a Scan or an (N, 3) / (N, 4) array of x, y, z[, intensity]; got {type(scan).__name__} {points.shape}")
    return Scan(points[:, :3], points[:, 3] if points.shape[1] == 4 else None, name=name)


def read_scan(path: str | Path, warn_no_intensity: bool = True) -> Scan:
    """One scan file. Without an intensity field, ``intensity`` is None and (unless ``warn_no_intensity``
    is False: a sequence says it once) a warning says the mask is off for it."""
    path = Path(path)
    if not path.is_file():
        raise ScanError(f"{path}: no such scan file")
    suffix = path.suffix.lower()
    if suffix == ".bin":
        columns = check_bin_size(path)
        data = np.fromfile(path, dtype=np.float32).reshape(-1, columns)
        _check_sensor_range(path, data[:, :4])
        return Scan(data[:, :3], data[:, 3], name=str(path))
    if suffix == ".npy":
        _check_npy_header(path)
        try:
            data = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise ScanError(f"{path}: not a numpy array file ({exc})") from None
        if data.ndim != 2 or data.shape[1] not in (3, 4, 5):
            raise ScanError(f"{path}: expected an N x 3, N x 4 or N x 5 array (x, y, z[, intensity[, time]]), got shape {data.shape}")
        if not np.issubdtype(data.dtype, np.number):
            raise ScanError(f"{path}: array dtype {data.dtype} is not numeric")
        intensity = data[:, 3] if data.shape[1] >= 4 else _no_intensity(path, warn_no_intensity)
        times = data[:, 4] if data.shape[1] == 5 else None
        return Scan(data[:, :3], intensity, name=str(path), time=times, time_field="column 5" if times is not None else None)
    if suffix in (".pcd", ".ply"):
        return _read_point_file(path, warn_no_intensity)
    raise ScanError(f"{path}: unsupported scan format {suffix!r} (supported: {', '.join(SCAN_SUFFIXES)})")


def check_bin_size(path: Path) -> int:
    """The float32 columns of a .bin scan, its size checked against them: nuScenes' ``*.pcd.bin`` has five
    (x, y, z, intensity, ring), KITTI's four. Only the name tells them apart: 4 rows of 5 are 5 rows of 4."""
    columns, layout = (
        (5, "a nuScenes .pcd.bin is float32 x, y, z, intensity, ring")
        if path.name.lower().endswith(".pcd.bin")
        else (4, "KITTI .bin is float32 x, y, z, intensity")
    )
    size = path.stat().st_size
    if size % (4 * columns):
        renamed = " (a nuScenes scan of 5 columns must keep its .pcd.bin name)" if columns == 4 and size % 20 == 0 else ""
        raise ScanError(f"{path}: size {size} bytes is not a multiple of {4 * columns} ({layout}){renamed}")
    return columns


MAX_SENSOR_RANGE = 1e4  # m: no LiDAR return is farther; values beyond it mean a wrong file layout


def _plausible(rows: np.ndarray) -> float:
    """Share of (x, y, z, intensity) rows that a sensor could have written: finite within range, or all NaN (no return)."""
    with np.errstate(invalid="ignore", over="ignore"):
        ok = np.isfinite(rows).all(axis=1) & (np.abs(rows[:, :3]) <= MAX_SENSOR_RANGE).all(axis=1)
        ok |= np.isnan(rows[:, :3]).all(axis=1)
    return float(ok.mean()) if len(rows) else 1.0


def _check_sensor_range(path: Path, data: np.ndarray) -> None:
    """A KITTI .bin is float32. float64 values read as float32 are mostly out of any sensor's range; a float32 scan
    saved as float64 (``astype(np.float64)``) can look plausible, but as float64 every value is a float32 one."""
    size, plausible = path.stat().st_size, _plausible(data)
    if size and size % 32 == 0:
        as64 = np.fromfile(path, dtype=np.float64).reshape(-1, 4)
        finite = as64[np.isfinite(as64).all(axis=1)]
        upcast = len(finite) and np.mean(finite == finite.astype(np.float32)) >= 0.99  # every value a float32 one
        if _plausible(as64) >= 0.99 and (plausible < 0.5 or upcast):
            raise ScanError(
                f"{path}: holds float64 values (read as float64 they are within a sensor's range"
                f"{', every one a float32 value' if upcast else ''}); KITTI .bin is float32 x, y, z, intensity: re-save it with .astype(np.float32)"
            )
    if plausible < 0.5:
        raise ScanError(f"{path}: most (x, y, z, intensity) rows are inf or beyond {MAX_SENSOR_RANGE:g} m: not a KITTI float32 .bin scan")


def _check_npy_header(path: Path) -> None:
    """The shape and dtype an .npy header claims, checked against the file's size before loading."""
    with open(path, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read(f)
        except Exception as exc:  # numpy's header parser raises ValueError, SyntaxError, TokenError, ...
            raise ScanError(f"{path}: not a numpy array file ({type(exc).__name__}: {exc})") from None
        held = path.stat().st_size - f.tell()
    need = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if dtype.hasobject:
        raise ScanError(f"{path}: holds Python objects, not numbers")
    if need > held:
        raise ScanError(f"{path}: header says shape {tuple(shape)} {dtype} ({need} bytes), the file holds {held}")


def _read_point_file(path: Path, warn_no_intensity: bool) -> Scan:
    try:
        xyz, intensity, times, clock = read_point_file(path)
    except PointFileError as exc:
        raise ScanError(str(exc)) from None
    intensity = intensity if intensity is not None else _no_intensity(path, warn_no_intensity)
    return Scan(xyz, intensity, name=str(path), time=times, time_field=clock)


def _no_intensity(path: Path, warn: bool) -> None:
    if warn:
        warnings.warn(f"{path}: no intensity field; the intensity mask is disabled for this scan", stacklevel=3)
    return None


def natural_key(path: Path) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def list_scans(folder: str | Path) -> list[Path]:
    """Scan files of a folder in natural order (2.bin before 10.bin); error if there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ScanError(f"{folder}: not a folder of scans")
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in SCAN_SUFFIXES and p.is_file()), key=natural_key)
    if not files:
        raise ScanError(f"{folder}: no scans found (looked for {', '.join(SCAN_SUFFIXES)})")
    return files
