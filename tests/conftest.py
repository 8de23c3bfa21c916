"""Shared fixtures: a small synthetic structured scene with exact normals (no simulator needed)."""

from __future__ import annotations

import numpy as np
import pytest

from snowlo.runtime.config import ModelConfig
from snowlo.runtime.geometry import prepare_frame
from snowlo.runtime.solver import euler_zyx_to_matrix


def scene_points(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n points on a street-like scene (ground, two facades, a cross wall, poles) with unit normals."""
    parts, normals = [], []
    counts = rng.multinomial(n, [0.3, 0.2, 0.2, 0.1, 0.2])
    # ground z = -1.7 with a gentle slope in x
    g = counts[0]
    xy = rng.uniform(-25, 25, (g, 2))
    parts.append(np.c_[xy, -1.7 + 0.02 * xy[:, 0]])
    nz = np.array([-0.02, 0.0, 1.0])
    normals.append(np.tile(nz / np.linalg.norm(nz), (g, 1)))
    # facades y = +-8 (one of them tilted in yaw)
    for c, y0, yaw in ((counts[1], 8.0, 0.0), (counts[2], -9.0, 0.15)):
        u = rng.uniform(-25, 25, c)
        z = rng.uniform(-1.7, 6.0, c)
        d = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        nrm = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        parts.append(np.c_[u * d[0], y0 + u * d[1], z])
        normals.append(np.tile(nrm, (c, 1)))
    # a cross wall x = 18
    c = counts[3]
    parts.append(np.c_[np.full(c, 18.0), rng.uniform(-8, 8, c), rng.uniform(-1.7, 5, c)])
    normals.append(np.tile([1.0, 0.0, 0.0], (c, 1)))
    # poles: vertical cylinders of radius 0.3
    c = counts[4]
    centres = np.array([[5.0, 4.0], [-6.0, -4.0], [12.0, -3.0], [-14.0, 5.0], [2.0, -6.0]])
    which = rng.integers(0, len(centres), c)
    ang = rng.uniform(-np.pi, np.pi, c)
    radial = np.c_[np.cos(ang), np.sin(ang)]
    parts.append(np.c_[centres[which] + 0.3 * radial, rng.uniform(-1.7, 4.0, c)])
    normals.append(np.c_[radial, np.zeros(c)])
    return np.concatenate(parts), np.concatenate(normals)


def se3(rx=0.0, ry=0.0, rz=0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = euler_zyx_to_matrix(rx, ry, rz)
    m[:3, 3] = t
    return m


def pair_frames(cfg: ModelConfig, motion: np.ndarray, seed: int = 0):
    """(source, target) prepared frames of the scene; source = scene seen after ``motion``.

    ``motion`` maps source coordinates into target coordinates (what the network estimates).
    """
    rng = np.random.default_rng(seed)
    n = cfg.points_per_level[0]
    tgt_xyz, tgt_n = scene_points(n, rng)
    src_world, src_n_world = scene_points(n, rng)
    inv = np.linalg.inv(motion)
    src_xyz = src_world @ inv[:3, :3].T + inv[:3, 3]
    src_n = src_n_world @ inv[:3, :3].T
    intensity = lambda: rng.uniform(0.05, 1.0, n)  # noqa: E731
    return (
        prepare_frame(src_xyz, src_n, intensity(), cfg),
        prepare_frame(tgt_xyz, tgt_n, intensity(), cfg),
    )


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def small_cfg() -> ModelConfig:
    return ModelConfig.small()
