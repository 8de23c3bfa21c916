"""PCA normals at query points from their neighbours in a cloud (the paper's normals, IV-A).

Used by preprocessing (the raw cloud's 50-NN at the N0 kept points) and by the refinement (30-NN in its
voxel cloud); the neighbours come from pykdtree or from the uniform grid of nearest.py.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pykdtree.kdtree import KDTree

from ._kernels import pca_normals
from .nearest import NearestIndex


class CloudTree:
    """A float32 cloud with its kd-tree, built once: on another thread while the caller does other work."""

    def __init__(self, cloud: np.ndarray):
        self.cloud = np.ascontiguousarray(cloud, dtype=np.float32)
        self.tree = KDTree(self.cloud, leafsize=16)


def estimate_normals_at(cloud: np.ndarray | CloudTree, query: np.ndarray, radius: float, max_nn: int) -> np.ndarray:
    """PCA normals at ``query`` from up to ``max_nn`` cloud neighbours within ``radius`` (Open3D's hybrid
    search), flipped to face the origin. Fewer than 3 neighbours: the unit vector towards the sensor."""
    return normals_and_spread_at(cloud, query, radius, max_nn)[0]


def normals_and_spread_at(
    cloud: np.ndarray | CloudTree, query: np.ndarray, radius: float, max_nn: int, search: Literal["kdtree", "grid"] = "kdtree"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``estimate_normals_at``, with each neighbourhood's spread (middle / largest eigenvalue: 0 a line,
    1 a disc; _kernels.pca_normals) and its neighbour count. ``search``: the neighbours from pykdtree
    (OpenMP; a ``CloudTree`` brings its own) or from a grid of ``radius`` cells (nearest.py: faster where a cell
    holds a few points, as in the refinement's 0.5 m voxels; slower in a dense raw cloud). The same neighbours
    either way (ties aside)."""
    if search not in ("grid", "kdtree") or (search == "grid" and isinstance(cloud, CloudTree)):
        raise ValueError(f"normals_and_spread_at: search must be 'kdtree' or 'grid' (a cloud without its tree), got {search!r}")
    built = cloud if isinstance(cloud, CloudTree) else CloudTree(cloud) if search == "kdtree" else None
    cloud32 = built.cloud if built is not None else np.ascontiguousarray(cloud, dtype=np.float32)
    query32 = np.ascontiguousarray(query, dtype=np.float32)
    if built is None:
        dist, idx = NearestIndex(cloud32, radius).query(query32, max_nn, radius)
    else:
        dist, idx = built.tree.query(query32, k=max_nn, distance_upper_bound=radius)
    count = np.isfinite(dist).sum(axis=1)  # missing neighbours come back as inf, sorted last
    normals, spread = pca_normals(cloud32, idx, count)  # only the first count[i] (valid) neighbours are read
    to_sensor = -query / np.maximum(np.linalg.norm(query, axis=1, keepdims=True), 1e-9)
    normals = np.where(count[:, None] >= 3, normals, to_sensor)
    flip = np.einsum("ij,ij->i", normals, to_sensor) < 0
    normals[flip] *= -1
    return normals / np.linalg.norm(normals, axis=1, keepdims=True), spread, count


__all__ = ["CloudTree", "estimate_normals_at", "normals_and_spread_at"]
