"""Voxel down-sampling: the mean of the points (and of a value per point) in each occupied voxel.

The grid is Open3D's (``voxel_down_sample``): origin half a voxel below the cloud's minimum, so the
voxels and their means are the same; the order differs: ours is sorted by voxel index (x fastest),
which is deterministic on any install, where Open3D's follows a hash map. numpy only, so the vehicle
runtime needs no Open3D.
"""

from __future__ import annotations

import numpy as np

# a grid with at most this many cells per point is counted densely (bincount) instead of sorted
_DENSE_CELLS_PER_POINT = 4


def cell_keys(cell: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One int64 key per point from its (3, N) non-negative voxel indices (x fastest), and the grid's extent."""
    extent = cell.max(axis=1) + 1
    return cell[0] + extent[0] * (cell[1] + extent[1] * cell[2]), extent  # < 2^63 for any scan extent


def voxel_downsample(points: np.ndarray, voxel: float, values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """(V, 3) float64 voxel means of ``points`` (N, 3), and of ``values`` (N,) when given."""
    if len(points) == 0:
        return np.empty((0, 3)), (np.empty(0) if values is not None else None)
    # one contiguous row per axis: numpy's reductions along the short axis of an (N, 3) array are
    # several times slower than along rows
    axes = np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)
    origin = axes.min(axis=1) - 0.5 * voxel
    cell = np.floor((axes - origin[:, None]) / voxel).astype(np.int64)
    key, extent = cell_keys(cell)
    cells = int(np.prod(extent))
    values = np.asarray(values, dtype=np.float64) if values is not None else None
    if cells <= _DENSE_CELLS_PER_POINT * len(key):
        # few cells (a coarse grid): count into every cell and keep the occupied ones, no sort; the same
        # voxels in the same (key) order as below, each mean summed in the same point order
        counts = np.bincount(key, minlength=cells)
        occupied = np.flatnonzero(counts)
        counts = counts[occupied]
        mean = lambda w: np.bincount(key, weights=w, minlength=cells)[occupied] / counts  # noqa: E731
    else:
        if cells < 2**31:
            key = key.astype(np.int32)  # sorts in ~2/3 of the time
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)  # voxels in key order
        mean = lambda w: np.bincount(inverse, weights=w, minlength=len(counts)) / counts  # noqa: E731
    means = np.stack([mean(axes[a]) for a in range(3)], axis=1)
    return means, (mean(values) if values is not None else None)
