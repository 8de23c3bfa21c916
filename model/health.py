"""Whether every weight of a model is alive: no weight matrix decayed to nothing, no parameter without a gradient.

The failure these catch killed MPWP's attention in the first shipped checkpoint: near-uniform attention,
gradients of 1e-13..1e-17, and Adam's coupled weight decay shrinking those weights to denormals. A checkpoint
is shipped only when both checks pass (docs/accuracy.md, "Gates").
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..runtime.sources import open_sequence
from .inputs import FrameInputs
from .loss import point_to_plane_loss
from .network import SnowLO
from .pairs import PairDataset

ALIVE = 1e-4  # a weight matrix whose largest |w| is below this does nothing
# "non-zero" in float32: a gradient below float32's rounding of the model's median gradient (eps 1.2e-7 times it) is
# indistinguishable from none. The dead attention's were 1e-11..1e-15 times the median; no scale is absolute (the
# default model's median gradient is 3e-6 at initialisation, ~1e-2 trained)
NO_SIGNAL = float(torch.finfo(torch.float32).eps)
WEAK = 1e-5  # below this times the median gradient: alive, but learning from a weak signal (reported, not gated)


def dead_weights(model: SnowLO) -> list[str]:
    """The weight matrices (2 or more dimensions) whose largest |w| is at most ALIVE."""
    return [f"{name} (max |w| {p.abs().max().item():.1e})" for name, p in model.named_parameters() if p.dim() >= 2 and not p.abs().max().item() > ALIVE]


def gradient_rms(model: SnowLO, drive: Path) -> dict[str, float]:
    """Each parameter's RMS gradient of the point-to-plane loss on the drive's pair (1, 0), from the identity."""
    model.zero_grad()
    pair = PairDataset([open_sequence(drive)], model.config)[1]
    source, target = FrameInputs.from_frames([pair.source]), FrameInputs.from_frames([pair.target])
    out = model(source, target)
    point_to_plane_loss(out.level_poses, source.xyz, target.xyz, target.normals, model.neighbour_search).backward()
    return {name: (p.grad.pow(2).mean().sqrt().item() if p.grad is not None else 0.0) for name, p in model.named_parameters()}


def weak_gradients(rms: dict[str, float], ratio: float = NO_SIGNAL) -> list[str]:
    """The parameters whose RMS gradient is not above ``ratio`` times the median's (NO_SIGNAL: the gate; WEAK)."""
    median = torch.tensor(list(rms.values())).median().item()
    return [f"{name} ({value:.1e} vs median {median:.1e})" for name, value in rms.items() if not value > ratio * median]


__all__ = ["ALIVE", "NO_SIGNAL", "WEAK", "dead_weights", "gradient_rms", "weak_gradients"]
