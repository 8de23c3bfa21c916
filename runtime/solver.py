"""Weighted point-to-plane solve (HPPLO-Net's W_po2pl_SVD; paper eq. svd; docs/design.md, "Formulas"), float64.

One linearised Gauss-Newton step of min_x sum_i w_i (n_i . (R s_i + t - d_i))^2 around R = I:
h_i = [s_i x n_i ; n_i], y_i = n_i . (d_i - s_i), A = sum w_i h_i h_i^T, b = sum w_i h_i y_i,
x = pinv(A) b, R = Rz(x3) Ry(x2) Rx(x1), t = x[3:6]. The weights scale rows of h; no N x N matrix.
The torch twin in snowlo.model.solver follows this file line by line; a test holds them equal.
"""

from __future__ import annotations

import numpy as np

PINV_RTOL = 1e-10  # singular values below rtol * largest are dropped (degenerate geometry, zero weights)


def euler_zyx_to_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    """R = Rz(rz) @ Ry(ry) @ Rx(rx)."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    return np.array(
        [
            [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
            [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
            [-sy, cy * sx, cy * cx],
        ]
    )


def solve_point_to_plane(src: np.ndarray, dst: np.ndarray, normals: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(4, 4) float64 transform T with T @ src ~ dst along the normals; see the module docstring."""
    s = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if not len(s) == len(d) == len(n) == len(w):
        raise ValueError(f"solve_point_to_plane: lengths differ (src {len(s)}, dst {len(d)}, normals {len(n)}, weights {len(w)})")
    h = np.concatenate([np.cross(s, n), n], axis=1)  # (N, 6)
    y = np.einsum("ij,ij->i", n, d - s)
    a = (h * w[:, None]).T @ h
    b = (h * w[:, None]).T @ y
    return transform_from_equations(a, b)


def transform_from_equations(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The step of the normal equations A x = b (x = pinv(A) b: rotations about x, y, z, then the translation)."""
    x = np.linalg.pinv(a, rtol=PINV_RTOL) @ b
    t = np.eye(4)
    t[:3, :3] = euler_zyx_to_matrix(x[0], x[1], x[2])
    t[:3, 3] = x[3:6]
    return t


def transform_points(t: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return xyz @ t[:3, :3].T + t[:3, 3]


def rotation_angle(r: np.ndarray) -> float:
    """Geodesic angle (rad) of a rotation matrix; atan2 form, accurate near 0 (arccos is not)."""
    sin_part = 0.5 * np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return float(np.arctan2(sin_part, (np.trace(r) - 1.0) / 2.0))


__all__ = ["PINV_RTOL", "euler_zyx_to_matrix", "rotation_angle", "solve_point_to_plane", "transform_from_equations", "transform_points"]
