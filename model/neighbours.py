"""Pluggable neighbour search for the warp-dependent kNN inside ``forward`` (cost volume, loss).

``TorchKnn`` (default) is exact brute force on tensors; ``HostKnn`` calls the runtime's
``geometry.knn`` (pykdtree), i.e. exactly what the deployed runtime does. Parity checks that
both give the same neighbour sets on the test frames. Indices carry no gradient. Training picks
``TorchKnn`` on a GPU and ``HostKnn`` on a CPU, where brute force over 8192 x 8192 points per level
was three quarters of each step (model/train.py).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch

from ..runtime import geometry


class NeighbourSearch(Protocol):
    def __call__(self, ref: torch.Tensor, query: torch.Tensor, k: int) -> torch.Tensor:
        """ref (B, N, 3), query (B, M, 3) -> (B, M, k) int64 indices into ref, nearest first."""
        ...


class TorchKnn:
    """Brute-force kNN in chunks of queries (keeps the distance matrix at a few hundred MB)."""

    def __init__(self, chunk: int = 4096):
        self.chunk = chunk

    @torch.no_grad()
    def __call__(self, ref: torch.Tensor, query: torch.Tensor, k: int) -> torch.Tensor:
        ref, query = ref.detach().float(), query.detach().float()
        parts = []
        for start in range(0, query.shape[1], self.chunk):
            q = query[:, start : start + self.chunk]
            d = torch.cdist(q, ref, compute_mode="donot_use_mm_for_euclid_dist")
            parts.append(d.topk(k, dim=-1, largest=False, sorted=True).indices)
        return torch.cat(parts, dim=1)


class HostKnn:
    """The runtime's kd-tree kNN, per batch element."""

    @torch.no_grad()
    def __call__(self, ref: torch.Tensor, query: torch.Tensor, k: int) -> torch.Tensor:
        r = ref.detach().float().cpu().numpy()  # float32 (numpy has no bfloat16; autocast may hand one over)
        q = query.detach().float().cpu().numpy()
        # a query of a diverged forward (non-finite, or so far off that float32 distances overflow and the kd-tree
        # answers an index past the end) gets index 0: in range, as brute force's arbitrary answer is, so that the
        # step fails in the solve and training skips it (train.py)
        lost = ~np.isfinite(q).all(axis=-1)
        idx = np.stack([geometry.knn(r[b], np.where(lost[b, :, None], 0.0, q[b]), k) for b in range(len(r))])
        idx[lost | (idx >= r.shape[1]).any(axis=-1)] = 0
        return torch.from_numpy(idx).to(ref.device)
