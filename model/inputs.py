"""The per-frame inputs and host indices that enter ``SnowLO.forward`` as tensors.

Built from ``snowlo.runtime.geometry.Frame`` (the one numpy implementation), so the torch model,
the ONNX graphs and the deployed runtime are fed exactly the same indices.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch

from ..runtime.geometry import Frame


@dataclass
class FrameInputs:
    """A batch of frames: float32 points/values and int64 host indices, batch first."""

    xyz: torch.Tensor  # (B, N0, 3)
    normals: torch.Tensor  # (B, N0, 3)
    intensity: torch.Tensor  # (B, N0)
    mask: torch.Tensor  # (B, N0) 1 = keep
    morans_i: torch.Tensor  # (B, N3)
    fps_idx1: torch.Tensor  # (B, N1) into l0
    fps_idx2: torch.Tensor  # (B, N2) into l1
    fps_idx3: torch.Tensor  # (B, N3) into l2
    group_idx1: torch.Tensor  # (B, N1, k_g) into l0
    group_idx2: torch.Tensor  # (B, N2, k_g) into l1
    group_idx3: torch.Tensor  # (B, N3, k_g) into l2
    patch_idx: torch.Tensor  # (B, N3, M) into l0
    up_idx0: torch.Tensor  # (B, N0, 3) into l1
    up_idx1: torch.Tensor  # (B, N1, 3) into l2
    up_idx2: torch.Tensor  # (B, N2, 3) into l3
    flow_idx0: torch.Tensor  # (B, N0, k_f) into l0
    flow_idx1: torch.Tensor  # (B, N1, k_f) into l1
    flow_idx2: torch.Tensor  # (B, N2, k_f) into l2
    flow_idx3: torch.Tensor  # (B, N3, k_f) into l3

    @classmethod
    def from_frames(cls, frames: Sequence[Frame]) -> FrameInputs:
        """Stack prepared frames (same point counts) into one batch."""
        arrays = [frame.arrays() for frame in frames]
        return cls(**{f.name: torch.from_numpy(np.stack([a[f.name] for a in arrays])) for f in fields(cls)})

    def to(self, device: torch.device, non_blocking: bool = False) -> FrameInputs:
        return FrameInputs(**{f.name: getattr(self, f.name).to(device, non_blocking=non_blocking) for f in fields(self)})

    def pin_memory(self) -> FrameInputs:
        """Page-locked copies (DataLoader(pin_memory=True) calls this), so host -> GPU copies overlap compute."""
        return FrameInputs(**{f.name: getattr(self, f.name).pin_memory() for f in fields(self)})

    def select(self, names: Sequence[str]) -> tuple[torch.Tensor, ...]:
        return tuple(getattr(self, name) for name in names)

    def up_idx(self, level: int) -> torch.Tensor:
        return getattr(self, f"up_idx{level}")

    def flow_idx(self, level: int) -> torch.Tensor:
        return getattr(self, f"flow_idx{level}")
