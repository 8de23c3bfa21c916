"""Scans in: KITTI .bin, .pcd, .ply, .npy, folders of them in natural order (DESIGN section 7)."""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .pointfiles import PointFileError, read_point_file

SCAN_SUFFIXES = (".bin", ".pcd", ".ply", ".npy")


class ScanError(ValueError):
    """A scan file that cannot be read; the message names the file and the problem."""


@dataclass
class Scan:
    """One LiDAR sweep in the sensor frame. ``intensity`` is None when the file has no such field."""

    xyz: np.ndarray  # (N, 3) float32
    intensity: np.ndarray | None = None  # (N,) float32, any scale (KITTI 0..1, Velodyne 0..255)
    name: str = "scan"

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, dtype=np.float32)
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise ScanError(f"{self.name}: points must be (N, 3), got shape {self.xyz.shape}")
        if self.intensity is not None:
            self.intensity = np.asarray(self.intensity, dtype=np.float32).reshape(-1)
            if len(self.intensity) != len(self.xyz):
                raise ScanError(f"{self.name}: {len(self.intensity)} intensities for {len(self.xyz)} points")


def read_scan(path: str | Path) -> Scan:
    path = Path(path)
    if not path.is_file():
        raise ScanError(f"{path}: no such scan file")
    suffix = path.suffix.lower()
    if suffix == ".bin":
        size = path.stat().st_size
        if size % 16:
            raise ScanError(f"{path}: size {size} bytes is not a multiple of 16 (KITTI .bin is float32 x, y, z, intensity)")
        data = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
        return Scan(data[:, :3], data[:, 3], name=str(path))
    if suffix == ".npy":
        try:
            data = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise ScanError(f"{path}: not a numpy array file ({exc})") from None
        if data.ndim != 2 or data.shape[1] not in (3, 4):
            raise ScanError(f"{path}: expected an N x 3 or N x 4 array, got shape {data.shape}")
        if not np.issubdtype(data.dtype, np.number):
            raise ScanError(f"{path}: array dtype {data.dtype} is not numeric")
        return Scan(data[:, :3], data[:, 3] if data.shape[1] == 4 else _no_intensity(path), name=str(path))
    if suffix in (".pcd", ".ply"):
        return _read_point_file(path)
    raise ScanError(f"{path}: unsupported scan format {suffix!r} (supported: {', '.join(SCAN_SUFFIXES)})")


def _read_point_file(path: Path) -> Scan:
    try:
        xyz, intensity = read_point_file(path)
    except PointFileError as exc:
        raise ScanError(str(exc)) from None
    return Scan(xyz, intensity if intensity is not None else _no_intensity(path), name=str(path))


def _no_intensity(path: Path) -> None:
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
