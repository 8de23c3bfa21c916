"""Unsupervised point-to-plane loss (paper eq. loss; docs/design.md, "Formulas").

For each level's composed pose (R^l, t^l): mean over source l0 points p of |n_q . (R p + t - q)|,
q the nearest target l0 point to R p + t and n_q its normal; the levels are summed.
"""

from __future__ import annotations

import torch

from .layers import gather
from .neighbours import NeighbourSearch
from .solver import transform_points


def point_to_plane_loss(
    level_poses: list[torch.Tensor],
    source_xyz: torch.Tensor,
    target_xyz: torch.Tensor,
    target_normals: torch.Tensor,
    neighbour_search: NeighbourSearch,
) -> torch.Tensor:
    total = source_xyz.new_zeros((), dtype=torch.float64)
    for pose in level_poses:
        moved = transform_points(pose, source_xyz)  # (B, N, 3) float64
        nearest = neighbour_search(target_xyz, moved.float(), 1)  # (B, N, 1)
        q = gather(target_xyz, nearest).squeeze(2).double()
        n_q = gather(target_normals, nearest).squeeze(2).double()
        total = total + ((moved - q) * n_q).sum(-1).abs().mean()
    return total


def pose_loss(level_poses: list[torch.Tensor], truth: torch.Tensor, source_xyz: torch.Tensor) -> torch.Tensor:
    """Supervised pose error where the true step is known (``truth`` (B, 4, 4), NaN rows elsewhere): for each
    level's pose, the mean distance between the source points moved by it and by the truth, summed over the
    levels, averaged over the batch (pairs without a truth count 0). Beyond the paper: docs/paper-silent.md."""
    known = torch.isfinite(truth.flatten(1)).all(1)
    if not known.any():
        return source_xyz.new_zeros((), dtype=torch.float64)
    truth = torch.where(known[:, None, None], truth, torch.eye(4, dtype=truth.dtype, device=truth.device))
    target = transform_points(truth, source_xyz)
    total = source_xyz.new_zeros((), dtype=torch.float64)
    for pose in level_poses:
        error = torch.linalg.vector_norm(transform_points(pose, source_xyz) - target, dim=-1).mean(-1)  # (B,)
        total = total + (error * known).mean()
    return total
