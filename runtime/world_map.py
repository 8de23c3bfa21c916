"""``snowlo run --map FILE``: the registered scans as one cloud in the first scan's frame, voxelised, with intensity.

Each frame's points (as the network saw them: deskewed, downsampled) are moved by its world pose into voxels of
``voxel_m``; a voxel keeps the mean of the points that fell in it and their mean intensity. The map stops taking new
voxels at ``max_points`` (the summary says so), so memory stays bounded on a long drive. Written as PLY or PCD by
FILE's suffix (pointfiles.point_file_bytes), atomically, when the run ends.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import UsageError
from .files import OutputExistsError, atomic_output, writable_folder
from .pointfiles import POINT_FILE_SUFFIXES, point_file_bytes
from .solver import transform_points

BITS = 21  # per axis of a packed voxel key: +-2^20 voxels (210 km at 0.2 m)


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
    """Voxel means of the registered points, at most ``max_points`` voxels."""

    def __init__(self, voxel_m: float = 0.2, max_points: int = 5_000_000) -> None:
        self.voxel_m, self.max_points = voxel_m, max_points
        self._index: dict[int, int] = {}  # packed voxel key -> row
        self._sums = np.zeros((0, 4))  # x, y, z, intensity summed over the points of each voxel
        self._counts = np.zeros(0, dtype=np.int64)
        self.full = False  # new voxels were passed over: the limit was reached

    def __len__(self) -> int:
        return len(self._index)

    def add(self, pose: np.ndarray, xyz: np.ndarray, intensity: np.ndarray) -> None:
        """One frame's points (its sensor frame) moved by ``pose`` (sensor into the map) into the voxels."""
        world = transform_points(pose, xyz.astype(np.float64))
        cells = np.floor(world / self.voxel_m).astype(np.int64) + (1 << (BITS - 1))
        keys = (cells[:, 0] << (2 * BITS)) | (cells[:, 1] << BITS) | cells[:, 2]
        keys, inverse = np.unique(keys, return_inverse=True)
        rows = np.array([self._index.get(k, -1) for k in keys.tolist()], dtype=np.int64)
        new = np.flatnonzero(rows < 0)
        room = max(0, self.max_points - len(self._index))
        if len(new) > room:
            self.full, new = True, new[:room]
        rows[new] = np.arange(len(self._index), len(self._index) + len(new))
        self._index.update(zip(keys[new].tolist(), rows[new].tolist()))
        self._reserve(len(self._index))
        kept = rows[inverse] >= 0  # points of voxels the map holds
        np.add.at(self._sums, rows[inverse][kept], np.column_stack([world, intensity.astype(np.float64)])[kept])
        np.add.at(self._counts, rows[inverse][kept], 1)

    def _reserve(self, size: int) -> None:
        """Room for ``size`` voxels, grown by doubling: a long drive copies its map a few times, not every frame."""
        if size > len(self._counts):
            capacity = max(size, 2 * len(self._counts), 4096)
            self._sums = np.concatenate([self._sums, np.zeros((capacity - len(self._sums), 4))])
            self._counts = np.concatenate([self._counts, np.zeros(capacity - len(self._counts), dtype=np.int64)])

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """(xyz, intensity) of the voxels: the means of their points."""
        size = len(self._index)
        means = self._sums[:size] / np.maximum(self._counts[:size], 1)[:, None]
        return means[:, :3], means[:, 3]

    def write(self, path: Path) -> Path:
        with atomic_output(path) as tmp:
            tmp.write_bytes(point_file_bytes(path.suffix, *self.points()))
        return path


__all__ = ["WorldMap", "check_map_output"]
