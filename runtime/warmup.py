"""Kernel warm-up: every numba kernel of the host compiled into numba's on-disk cache once, not in the first run."""

from __future__ import annotations

import numpy as np

from ._kernels import (
    _fps_kernel,
    deskew_kernel,
    grid_count_within_kernel,
    grid_knn_kernel,
    grid_nearest_kernel,
    morans_i_kernel,
    pca_normals,
    refine_equations_kernel,
    smallest_eigenvector,
    voxel_map_kernel,
    voxel_map_rehash_kernel,
    voxel_means_kernel,
)  # fmt: skip
from .deskew import deskew
from .geometry import farthest_point_sample, knn, spherical_morans_i
from .nearest import NearestIndex
from .normals import estimate_normals_at, normals_and_spread_at
from .refine import refine_clouds, refinement_cloud
from .voxels import voxel_downsample
from .world_map import WorldMap


def compile_kernels() -> list[str]:
    """Run every numba kernel of the host once on a tiny input, with the argument types a frame uses,
    so that each is compiled into numba's on-disk cache (beside the package, or the user's cache
    folder where that is read-only) now rather than in the first run: ``snowlo compile``, which
    scripts/setup.sh runs after installing. Returns the kernels' names."""
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(64, 3)).astype(np.float32)
    farthest_point_sample(xyz, 8)
    spherical_morans_i(xyz, knn(xyz, xyz[:4], 8))
    estimate_normals_at(xyz, xyz[:8], 4.0, 16)
    normals_and_spread_at(xyz, xyz[:8], 1.0, 16, search="grid")  # pca_normals again, with the grid's int64 indices
    NearestIndex(xyz, 1.0).nearest(xyz[:8], 1.0)
    NearestIndex(xyz, 1.0).count_within(xyz[:8], 1.0, 3)  # the isolated-voxel test
    deskew(xyz, np.linspace(0.0, 0.1, len(xyz)), np.eye(4), 0.1)
    for points in (xyz, xyz.astype(np.float64)):  # scans come as float32, clouds built here as float64
        voxel_downsample(points, 0.5)
        voxel_downsample(points, 0.5, np.ones(len(points)))
    cloud = refinement_cloud(rng.normal(size=(400, 3)) * 3, None)
    refine_clouds(cloud, cloud, np.eye(4))
    world_map = WorldMap(0.5, max_points=10)
    world_map.add(np.eye(4), xyz, np.ones(len(xyz), dtype=np.float32))
    voxel_map_rehash_kernel(np.zeros(4, dtype=np.int64), 4, 8)  # the map's table grown, as a long drive grows it
    kernels = (_fps_kernel, pca_normals, smallest_eigenvector, morans_i_kernel, grid_nearest_kernel, grid_knn_kernel, deskew_kernel)
    kernels += (refine_equations_kernel, voxel_means_kernel, grid_count_within_kernel, voxel_map_kernel, voxel_map_rehash_kernel)
    return [kernel.__name__ for kernel in kernels]


__all__ = ["compile_kernels"]
