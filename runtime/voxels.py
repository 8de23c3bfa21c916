"""Voxel down-sampling: the mean of the points (and of a value per point) in each occupied voxel.

The grid is Open3D's (``voxel_down_sample``): origin half a voxel below the cloud's minimum, so the
voxels and their means are the same; the order differs: ours is sorted by voxel index (x fastest),
which is deterministic on any install, where Open3D's follows a hash map. The runtime needs no Open3D:
one pass of a numba kernel over a hash table (_kernels.voxel_means_kernel), then only the occupied voxels
are sorted (numpy's unique sorted every point: 2-3.5x the time on a 209k-point scan).
"""

from __future__ import annotations

import numpy as np

from ._kernels import voxel_means_kernel


def cell_keys(cell: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One int64 key per point from its (3, N) non-negative voxel indices (x fastest), and the grid's extent."""
    extent = cell.max(axis=1) + 1
    return cell[0] + extent[0] * (cell[1] + extent[1] * cell[2]), extent  # < 2^63 for any scan extent


def voxel_downsample(points: np.ndarray, voxel: float, values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """(V, 3) float64 voxel means of ``points`` (N, 3), and of ``values`` (N,) when given."""
    if len(points) == 0:
        return np.empty((0, 3)), (np.empty(0) if values is not None else None)
    points = np.asarray(points)
    if points.dtype not in (np.float32, np.float64):
        points = points.astype(np.float64)
    given = np.ascontiguousarray(values, dtype=np.float64) if values is not None else np.empty(0)
    means, value_means = voxel_means_kernel(np.ascontiguousarray(points), given, float(voxel))
    return means, (value_means if values is not None else None)
