"""The weighted point-to-plane solve against transforms the tests choose."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from snowlo.model import solver as torch_solver
from snowlo.runtime.solver import rotation_angle, solve_point_to_plane, transform_points

from .conftest import scene_points, se3


def _exact_pair(rng, motion, n=2000):
    src, normals = scene_points(n, rng)
    return src, transform_points(motion, src), normals


def test_pure_translation_is_recovered_exactly(rng):
    motion = se3(t=(0.8, -0.3, 0.05))
    src, dst, normals = _exact_pair(rng, motion)
    est = solve_point_to_plane(src, dst, normals, np.ones(len(src)))
    np.testing.assert_allclose(est, motion, atol=1e-9)


@pytest.mark.parametrize("degrees", [0.5, 1.0, 2.0])
def test_small_rotation_within_linearisation_error(rng, degrees):
    # One linearised step: sin/cos are replaced by first order terms, so the rotation error is
    # second order in the angle. We allow theta^2 (1.2e-3 rad at 2 deg) and 0.5 * theta^2 * 20 m in t.
    theta = np.deg2rad(degrees)
    motion = se3(rx=0.3 * theta, ry=-0.2 * theta, rz=theta, t=(0.5, 0.1, -0.02))
    src, dst, normals = _exact_pair(rng, motion)
    # normals of the source surface: the solve linearises around the source pose
    est = solve_point_to_plane(src, dst, normals, np.ones(len(src)))
    rot_err = rotation_angle(est[:3, :3].T @ motion[:3, :3])
    assert rot_err <= theta**2
    assert np.linalg.norm(est[:3, 3] - motion[:3, 3]) <= 0.5 * theta**2 * 20
    assert rot_err < 0.2 * theta  # and it really did rotate


def test_zero_weight_outliers_are_ignored(rng):
    motion = se3(t=(0.4, 0.2, 0.0))
    src, dst, normals = _exact_pair(rng, motion)
    w = np.ones(len(src))
    bad = rng.choice(len(src), 300, replace=False)
    dst = dst.copy()
    dst[bad] += rng.normal(scale=5.0, size=(300, 3))
    spoiled = solve_point_to_plane(src, dst, normals, w)
    assert np.abs(spoiled[:3, 3] - motion[:3, 3]).max() > 1e-2  # the outliers do matter at weight 1
    w[bad] = 0.0
    np.testing.assert_allclose(solve_point_to_plane(src, dst, normals, w), motion, atol=1e-9)


def test_all_zero_weights_give_identity(rng):
    src, dst, normals = _exact_pair(rng, se3(t=(1, 0, 0)), n=100)
    np.testing.assert_array_equal(solve_point_to_plane(src, dst, normals, np.zeros(100)), np.eye(4))


def test_torch_solver_equals_numpy_solver(rng):
    motion = se3(rx=0.01, ry=0.02, rz=-0.03, t=(0.3, -0.2, 0.1))
    src, dst, normals = _exact_pair(rng, motion, n=1500)
    dst = dst + rng.normal(scale=0.02, size=dst.shape)
    w = rng.uniform(0, 1, len(src))
    want = solve_point_to_plane(src, dst, normals, w)
    got = torch_solver.solve_point_to_plane(*(torch.from_numpy(a)[None] for a in (src, dst, normals, w)))
    assert got.dtype == torch.float64
    np.testing.assert_allclose(got[0].numpy(), want, rtol=0, atol=1e-12)


def test_mismatched_lengths_are_an_error():
    with pytest.raises(ValueError, match="lengths differ"):
        solve_point_to_plane(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), np.ones(2))
