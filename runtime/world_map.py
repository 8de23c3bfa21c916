"""``snowlo run --map FILE``: the registered scans as one cloud in the first scan's frame, voxelised, with intensity.

Each frame's points (as the network saw them: deskewed, downsampled) are moved by its world pose into voxels of
``voxel_m``; a voxel keeps the mean of the points that fell in it and their mean intensity. The map stops taking new
voxels at ``max_points`` (2 million by default, ~150 MB; the summary says so), so memory stays bounded on a long drive. Written as PLY or PCD by
FILE's suffix (pointfiles.point_file_bytes), atomically, when the run ends.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._kernels import voxel_map_kernel, voxel_map_rehash_kernel
from .errors import UsageError
from .files import OutputExistsError, atomic_output, writable_folder
from .pointfiles import POINT_FILE_SUFFIXES, point_file_bytes
from .solver import transform_points


def check_map_output(path: Path, voxel_m: float, max_points: int) -> None:
    """Before any work: a new .ply or .pcd file in a writable folder, a positive voxel size and point limit."""
    if path.suffix.lower() not in POINT_FILE_SUFFIXES:
        raise UsageError(f"--map {path}: the file name must end in {' or '.join(POINT_FILE_SUFFIXES)}")
    if path.exists():
        raise OutputExistsError(f"{path}: already exists; not overwriting it (choose a new --map file)")
    if not (voxel_m > 0 and np.isfinite(voxel_m)) or max_points < 1:
        raise UsageError(f"--map-voxel {voxel_m:g} and --map-points {max_points}: a voxel size in m > 0 and a point count >= 1")
    writable_folder(path.parent, "--map folder")


class WorldMap:
    """Voxel means of the registered points, at most ``max_points`` voxels, in a hash table kept between frames
    (_kernels.voxel_map_kernel: ~75 bytes a voxel, where a Python dict took ~180 and 13 ms a frame)."""

    def __init__(self, voxel_m: float = 0.2, max_points: int = 2_000_000) -> None:
        self.voxel_m, self.max_points = voxel_m, max_points
        self._table = np.full(1 << 15, -1, dtype=np.int64)  # hash slot -> row
        self._keys = np.zeros(0, dtype=np.int64)
        self._sums = np.zeros((0, 4))  # x, y, z, intensity summed over the points of each voxel
        self._counts = np.zeros(0, dtype=np.int64)
        self._size = 0
        self.full = False  # new voxels were passed over: the limit was reached

    def __len__(self) -> int:
        return self._size

    def add(self, pose: np.ndarray, xyz: np.ndarray, intensity: np.ndarray) -> None:
        """One frame's points (its sensor frame) moved by ``pose`` (sensor into the map) into the voxels."""
        world = transform_points(pose, xyz.astype(np.float64))
        self._reserve(min(self._size + len(world), self.max_points))
        values = np.ascontiguousarray(intensity, dtype=np.float64)
        self._size, passed = voxel_map_kernel(self._table, self._keys, self._sums, self._counts, self._size, world, values, self.voxel_m, self.max_points)
        self.full = self.full or passed > 0

    def _reserve(self, rows: int) -> None:
        """Room for ``rows`` voxels and a table at most half full, grown by doubling (a few copies on a long drive)."""
        if rows > len(self._keys):
            capacity = min(max(rows, 2 * len(self._keys), 4096), self.max_points)
            grow = capacity - len(self._keys)
            self._keys = np.concatenate([self._keys, np.zeros(grow, dtype=np.int64)])
            self._sums = np.concatenate([self._sums, np.zeros((grow, 4))])
            self._counts = np.concatenate([self._counts, np.zeros(grow, dtype=np.int64)])
        if 2 * rows > len(self._table):
            size = len(self._table)
            while 2 * rows > size:
                size *= 2
            self._table = voxel_map_rehash_kernel(self._keys, self._size, size)

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """(xyz, intensity) of the voxels: the means of their points."""
        means = self._sums[: self._size] / np.maximum(self._counts[: self._size], 1)[:, None]
        return means[:, :3], means[:, 3]

    def write(self, path: Path) -> Path:
        with atomic_output(path) as tmp:
            tmp.write_bytes(point_file_bytes(path.suffix, *self.points()))
        return path


__all__ = ["WorldMap", "check_map_output"]
