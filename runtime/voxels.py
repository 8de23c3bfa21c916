"""Voxel down-sampling: the mean of the points (and of a value per point) in each occupied voxel.

The grid is Open3D's (``voxel_down_sample``): origin half a voxel below the cloud's minimum, so the
voxels and their means are the same; the order differs: ours is sorted by voxel index (x fastest),
which is deterministic on any install, where Open3D's follows a hash map. numpy only, so the vehicle
runtime needs no Open3D.
"""

from __future__ import annotations

import numpy as np


def voxel_downsample(points: np.ndarray, voxel: float, values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """(V, 3) float64 voxel means of ``points`` (N, 3), and of ``values`` (N,) when given."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.empty((0, 3)), (np.empty(0) if values is not None else None)
    origin = points.min(axis=0) - 0.5 * voxel
    cell = np.floor((points - origin) / voxel).astype(np.int64)
    extent = cell.max(axis=0) + 1
    key = cell[:, 0] + extent[0] * (cell[:, 1] + extent[1] * cell[:, 2])  # < 2^63 for any scan extent
    if np.prod(extent) < 2**31:
        key = key.astype(np.int32)  # sorts in ~2/3 of the time
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)  # voxels in key order
    means = np.stack([np.bincount(inverse, weights=points[:, axis], minlength=len(counts)) for axis in range(3)], axis=1) / counts[:, None]
    if values is None:
        return means, None
    return means, np.bincount(inverse, weights=np.asarray(values, dtype=np.float64), minlength=len(counts)) / counts
