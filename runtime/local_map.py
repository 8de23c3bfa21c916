"""The refinement's target when streaming: the previous scan, and the ground of the few scans before it.

On open ground one scan's rings sample the ground every few metres and the next scan's rings lie at the same
ranges, so the nearest neighbour of a ring point is the same ring whatever the vehicle did, and the
refinement is drawn towards zero motion. Scans from other positions fill the ground between the rings, as
KISS-ICP's local map does. Only ground points are taken from older scans: their snow is elsewhere in each
scan (docs/paper-silent.md, "local map"). Each point keeps its own scan's normal, rotated.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from .nearest import NearestIndex
from .refine import RefinementCloud
from .solver import transform_points
from .voxels import cell_keys


class LocalMap:
    """``add(cloud, world_pose, ground_plane)`` per registered scan; ``target()``: the map in the newest scan's frame."""

    def __init__(self, scans: int, ground_band_m: float, voxel_m: float, range_m: float, reach_m: float):
        """``reach_m``: the refinement's max_distance_m, the cell of the map's NearestIndex."""
        self.ground_band_m, self.voxel_m, self.range_m, self.reach_m = ground_band_m, voxel_m, range_m, reach_m
        self._scans: deque[tuple[RefinementCloud, np.ndarray, tuple[np.ndarray, np.ndarray] | None]] = deque(maxlen=scans)
        self._target: RefinementCloud | None = None  # built on first use after each add

    def reset(self) -> None:
        self._scans.clear()
        self._target = None

    def __len__(self) -> int:
        return len(self._scans)

    def add(self, cloud: RefinementCloud, world_pose: np.ndarray, ground_plane: np.ndarray | None) -> None:
        """``ground_plane`` (a, b, c, d) in the scan's frame, or None: the scan serves only as the newest."""
        xyz = cloud.xyz.astype(np.float64)
        ground = None  # its points within the band, selected once: what it adds to the map while older
        if ground_plane is not None:
            band = np.abs(xyz @ ground_plane[:3] + ground_plane[3]) < self.ground_band_m
            ground = (xyz[band], cloud.normals[band].astype(np.float64))
        self._scans.append((cloud, np.asarray(world_pose, dtype=np.float64), ground))
        self._target = None

    def target(self) -> RefinementCloud:
        """``build()``, once per added scan."""
        if self._target is None:
            self._target = self.build()
        return self._target

    def build(self) -> RefinementCloud:
        """The map in the newest scan's frame (its cloud itself where no older scan adds a point)."""
        newest, newest_pose, _ = self._scans[-1]
        to_newest = np.linalg.inv(newest_pose)
        xyz, normals = [newest.xyz.astype(np.float64)], [newest.normals.astype(np.float64)]
        for _, pose, ground in reversed(list(self._scans)[:-1]):  # newer first: each voxel keeps its first point
            if ground is None:
                continue
            relative = to_newest @ pose
            points = transform_points(relative, ground[0])
            near = np.einsum("ij,ij->i", points, points) <= self.range_m**2  # of the newest scan's sensor
            xyz.append(points[near])
            normals.append(ground[1][near] @ relative[:3, :3].T)
        if len(xyz) == 1 or len(newest.xyz) == 0:
            return newest
        xyz, normals = np.concatenate(xyz), np.concatenate(normals)
        voxel_m, reach_m = (newest.settings.voxel_m, newest.settings.max_distance_m) if newest.settings else (self.voxel_m, self.reach_m)  # its scale
        cell = np.floor(xyz.T / voxel_m).astype(np.int64)
        key, _ = cell_keys(cell - cell.min(axis=1, keepdims=True))
        _, first = np.unique(key, return_index=True)  # each voxel's first point: the newest scan's where it has one
        older = np.sort(first[first >= len(newest.xyz)])  # voxels the newest scan leaves empty
        keep = np.concatenate([np.arange(len(newest.xyz)), older])  # every point of the newest scan, in its order
        points = np.ascontiguousarray(xyz[keep], dtype=np.float32)
        return RefinementCloud(points, normals[keep].astype(np.float32), NearestIndex(points, reach_m), newest.settings)


__all__ = ["LocalMap"]
