"""A small analytic street scene with exact normals: example inputs for export, parity and tests.

Not the LiDAR simulator (no beams, no occlusion): points are sampled uniformly on surfaces, so
frames are ready for ``geometry.prepare_frame`` without preprocessing.
"""

from __future__ import annotations

import numpy as np

from ..runtime.config import ModelConfig
from ..runtime.geometry import Frame, prepare_frame
from ..runtime.solver import euler_zyx_to_matrix


def scene_points(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n points on a street-like scene (sloped ground, two facades, a cross wall, poles) with unit normals."""
    parts, normals = [], []
    counts = rng.multinomial(n, [0.3, 0.2, 0.2, 0.1, 0.2])
    g = counts[0]
    xy = rng.uniform(-25, 25, (g, 2))
    parts.append(np.c_[xy, -1.7 + 0.02 * xy[:, 0]])
    nz = np.array([-0.02, 0.0, 1.0])
    normals.append(np.tile(nz / np.linalg.norm(nz), (g, 1)))
    for c, y0, yaw in ((counts[1], 8.0, 0.0), (counts[2], -9.0, 0.15)):  # facades, one yawed
        u = rng.uniform(-25, 25, c)
        d = np.array([np.cos(yaw), np.sin(yaw)])
        parts.append(np.c_[u * d[0], y0 + u * d[1], rng.uniform(-1.7, 6.0, c)])
        normals.append(np.tile([-np.sin(yaw), np.cos(yaw), 0.0], (c, 1)))
    c = counts[3]  # cross wall x = 18
    parts.append(np.c_[np.full(c, 18.0), rng.uniform(-8, 8, c), rng.uniform(-1.7, 5, c)])
    normals.append(np.tile([1.0, 0.0, 0.0], (c, 1)))
    c = counts[4]  # poles of radius 0.3
    centres = np.array([[5.0, 4.0], [-6.0, -4.0], [12.0, -3.0], [-14.0, 5.0], [2.0, -6.0]])
    which = rng.integers(0, len(centres), c)
    ang = rng.uniform(-np.pi, np.pi, c)
    radial = np.c_[np.cos(ang), np.sin(ang)]
    parts.append(np.c_[centres[which] + 0.3 * radial, rng.uniform(-1.7, 4.0, c)])
    normals.append(np.c_[radial, np.zeros(c)])
    return np.concatenate(parts), np.concatenate(normals)


def se3(rx: float = 0.0, ry: float = 0.0, rz: float = 0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = euler_zyx_to_matrix(rx, ry, rz)
    m[:3, 3] = t
    return m


def synthetic_frames(cfg: ModelConfig, count: int, seed: int = 0) -> tuple[list[Frame], np.ndarray]:
    """``count`` frames of a vehicle driving along the scene, and their world poses (count, 4, 4)."""
    rng = np.random.default_rng(seed)
    n = cfg.points_per_level[0]
    frames, poses = [], []
    for i in range(count):
        pose = se3(rz=0.015 * i, t=(0.8 * i, 0.05 * i, 0.0))
        world, world_n = scene_points(n, rng)
        inv = np.linalg.inv(pose)
        xyz = world @ inv[:3, :3].T + inv[:3, 3]
        frames.append(prepare_frame(xyz, world_n @ inv[:3, :3].T, rng.uniform(0.05, 1.0, n), cfg))
        poses.append(pose)
    return frames, np.stack(poses)
