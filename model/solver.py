"""Differentiable torch twin of ``snowlo.runtime.solver`` (weighted point-to-plane, docs/design.md, "Formulas").

Same formula, same order, float64, batched; a test holds it equal to the numpy solver.
"""

from __future__ import annotations

import torch

from ..runtime.solver import PINV_RTOL


def euler_zyx_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """x (B, 3) = (rx, ry, rz) -> (B, 3, 3) R = Rz(rz) Ry(ry) Rx(rx)."""
    cx, cy, cz = torch.cos(x).unbind(-1)
    sx, sy, sz = torch.sin(x).unbind(-1)
    rows = [
        torch.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx], -1),
        torch.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx], -1),
        torch.stack([-sy, cy * sx, cy * cx], -1),
    ]
    return torch.stack(rows, -2)


def solve_point_to_plane(src: torch.Tensor, dst: torch.Tensor, normals: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """src, dst, normals (B, N, 3), weights (B, N) -> (B, 4, 4) float64."""
    s, d, n, w = (t.double() for t in (src, dst, normals, weights))
    h = torch.cat([torch.linalg.cross(s, n, dim=-1), n], dim=-1)  # (B, N, 6)
    y = (n * (d - s)).sum(-1)  # (B, N)
    hw = h * w.unsqueeze(-1)
    a = hw.transpose(1, 2) @ h  # (B, 6, 6)
    b = (hw.transpose(1, 2) @ y.unsqueeze(-1)).squeeze(-1)  # (B, 6)
    x = (torch.linalg.pinv(a, rtol=PINV_RTOL) @ b.unsqueeze(-1)).squeeze(-1)
    t = torch.eye(4, dtype=torch.float64, device=s.device).repeat(s.shape[0], 1, 1)
    t[:, :3, :3] = euler_zyx_to_matrix(x[:, :3])
    t[:, :3, 3] = x[:, 3:]
    return t


def transform_points(t: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    """t (B, 4, 4), xyz (B, N, 3) -> R xyz + t in t's dtype."""
    xyz = xyz.to(t.dtype)
    return xyz @ t[:, :3, :3].transpose(1, 2) + t[:, None, :3, 3]


def rotate_vectors(t: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return v.to(t.dtype) @ t[:, :3, :3].transpose(1, 2)
