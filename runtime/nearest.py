"""The neighbour searches in a uniform grid: each warped voxel's nearest target voxel within a reach and each
voxel's neighbours for its normal (the refinement), and each voxel's count of neighbours (the isolated-voxel test).

Cells are the size of the reach, so a query looks at the 27 cells around it (``_kernels.grid_nearest_kernel``,
``grid_knn_kernel`` for k neighbours), on the calling thread. It gives the kd-tree's answers with the same
float32 distances (tests/test_nearest.py); it is faster where cells hold a few points (0.5 m voxels) and slower
in a dense raw cloud, where the paper's normals stay on pykdtree (docs/paper-silent.md has the figures).
"""

from __future__ import annotations

import numpy as np

from ._kernels import grid_count_within_kernel, grid_knn_kernel, grid_nearest_kernel

# at most this many cells per point (and 2^24 in all): a sparse cloud spread over a large box gets coarser
# cells, which changes only the speed (the search looks at more points per cell), never the answer
_MAX_CELLS_PER_POINT = 64
_MAX_CELLS = 2**24


class NearestIndex:
    """``NearestIndex(points, cell_m)``; ``nearest(query, max_distance)``: each query point's nearest point."""

    def __init__(self, points: np.ndarray, cell_m: float):
        points = np.ascontiguousarray(points, dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"NearestIndex: points must be (N, 3), got shape {points.shape}")
        if not cell_m > 0:
            raise ValueError(f"NearestIndex: cell_m must be positive, got {cell_m}")
        if not np.isfinite(points).all():
            raise ValueError("NearestIndex: points have NaN or inf coordinates")
        self.size = len(points)
        low = points.min(axis=0).astype(np.float64) if len(points) else np.zeros(3)
        extent = (points.max(axis=0).astype(np.float64) - low) if len(points) else np.zeros(3)
        budget = min(_MAX_CELLS, _MAX_CELLS_PER_POINT * max(len(points), 1))
        self.cell = max(float(cell_m), float(np.prod(extent) / budget) ** (1.0 / 3.0))
        while np.prod(extent // self.cell + 1) > budget:  # a flat or thin box: the cube root was not enough
            self.cell *= 1.25
        self.origin = low
        cell = np.floor((points - low) / self.cell).astype(np.int64)  # as the kernel places a query
        self.dims = cell.max(axis=0) + 1 if len(points) else np.ones(3, np.int64)
        key = (cell[:, 0] * self.dims[1] + cell[:, 1]) * self.dims[2] + cell[:, 2]
        self.order = np.argsort(key, kind="stable")  # sorted position -> index into points
        self.points = np.ascontiguousarray(points[self.order])
        counts = np.bincount(key, minlength=int(np.prod(self.dims)))
        self.cell_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def nearest(self, query: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
        """(distance (Q,) float32, index (Q,) int64) of each query point's nearest point within
        ``max_distance``; (inf, len(points)) where there is none, as pykdtree's ``distance_upper_bound``."""
        query = self._checked(query, max_distance)
        if self.size == 0:
            return np.full(len(query), np.inf, np.float32), np.zeros(len(query), np.int64)
        distance, position = grid_nearest_kernel(query, self.points, self.cell_start, self.origin, self.cell, self.dims, float(max_distance))
        return distance, self._indices(position)

    def query(self, query: np.ndarray, k: int, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
        """(distance (Q, k) float32, index (Q, k) int64): each query point's ``k`` nearest points within
        ``max_distance``, nearest first, padded with (inf, len(points)), as pykdtree's
        ``query(query, k, distance_upper_bound=max_distance)``. The search looks at most
        max_distance / cell shells of cells around each point: the bound is what makes it fast, so it
        is required (and finite)."""
        query = self._checked(query, max_distance)
        if k < 1:
            raise ValueError(f"NearestIndex.query: k must be >= 1, got {k}")
        if self.size == 0:
            return np.full((len(query), k), np.inf, np.float32), np.zeros((len(query), k), np.int64)
        distance, position = grid_knn_kernel(query, self.points, self.cell_start, self.origin, self.cell, self.dims, int(k), float(max_distance))
        return distance, self._indices(position)

    def count_within(self, query: np.ndarray, max_distance: float, enough: int) -> np.ndarray:
        """(Q,) int64: how many points lie nearer than ``max_distance`` to each query point, counted up to
        ``enough`` (a point that is one of them counts too): the isolated-voxel test, without the neighbours."""
        query = self._checked(query, max_distance)
        if enough < 1:
            raise ValueError(f"NearestIndex.count_within: enough must be >= 1, got {enough}")
        if self.size == 0:
            return np.zeros(len(query), np.int64)
        return grid_count_within_kernel(query, self.points, self.cell_start, self.origin, self.cell, self.dims, float(max_distance), int(enough))

    def _checked(self, query: np.ndarray, max_distance: float) -> np.ndarray:
        query = np.ascontiguousarray(query, dtype=np.float32)
        if query.ndim != 2 or query.shape[1] != 3:
            raise ValueError(f"NearestIndex: query must be (Q, 3), got shape {query.shape}")
        if not 0 < max_distance < np.inf:
            raise ValueError(f"NearestIndex: max_distance must be positive and finite, got {max_distance}")
        return query

    def _indices(self, position: np.ndarray) -> np.ndarray:
        """Sorted positions -> indices into the points; none found (-1) -> len(points)."""
        found = position >= 0
        return np.where(found, self.order[np.where(found, position, 0)], self.size)


__all__ = ["NearestIndex"]
