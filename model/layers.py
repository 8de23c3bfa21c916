"""Small building blocks shared by the network: gathers, MLPs, attention, PointConv, IDW up-sampling.

Layout is channels-last everywhere: points are (B, N, C); grouped neighbourhoods are (B, N, k, C).
Every op here exports to plain ONNX (Gather, MatMul, Softmax, ScatterElements).
"""

from __future__ import annotations

import contextlib
import math

import torch
from torch import nn


def gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values (B, N, C), index (B, ...) int64 -> (B, ..., C): values[b, index[b, ...]].

    A row gather on the flattened (B*N, C) tensor (ONNX Gather on axis 0): expanding the index to
    every channel for GatherElements made the gathers half of a flow head's time.
    """
    batch, points, channels = values.shape[0], values.shape[1], values.shape[-1]
    offsets = torch.arange(batch, device=index.device).reshape(batch, *([1] * (index.dim() - 1))) * points
    rows = (index + offsets).reshape(-1)
    return values.reshape(batch * points, channels).index_select(0, rows).reshape(*index.shape, channels)


def gather_scalar(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values (B, N), index (B, ...) -> (B, ...)."""
    return gather(values.unsqueeze(-1), index).squeeze(-1)


def scatter_max(values: torch.Tensor, index: torch.Tensor, size: int | torch.SymInt) -> torch.Tensor:
    """Largest of ``values`` (B, ...) landing on each of ``size`` slots via ``index`` (B, ...); 0 elsewhere.

    Used with values in [0, 1], so the zero start never wins over a real value. This is the paper's
    "scatter back ... select maximum" conflict rule for points shared by several patches.
    """
    batch = values.shape[0]
    out = values.new_zeros(batch, size)
    return out.scatter_reduce(1, index.reshape(batch, -1), values.reshape(batch, -1), reduce="amax", include_self=True)


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, fuse_on_export: bool = False) -> torch.Tensor:
    """softmax(Q K^T / sqrt(d_k)) V over the second-to-last axis (paper eqs. A_2, A).

    Written out rather than F.scaled_dot_product_attention: on CPU that falls back to a math path
    with extra masking passes over the score matrix. ``fuse_on_export``: inside ``fused_attention_export()``
    the same map is traced as one ``snowlo::attention`` node, which the exporter writes as onnxruntime's
    fused (flash) MultiHeadAttention (export/exporter.py): worth it for the l0 non-local block, whose scores
    then never materialise; the small patch attentions are faster as plain MatMul + Softmax.
    """
    scale = q.shape[-1] ** -0.5
    if fuse_on_export and _FUSED_EXPORT:
        lead = q.shape[:-2]  # attention is independent per leading index: run it as one batch axis
        fused = torch.ops.snowlo.attention(q.reshape(-1, *q.shape[-2:]), k.reshape(-1, *k.shape[-2:]), v.reshape(-1, *v.shape[-2:]), scale)
        return fused.reshape(*lead, q.shape[-2], v.shape[-1])
    return _attention_math(q, k, v, scale)


def _attention_math(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> torch.Tensor:
    return torch.matmul(torch.softmax(torch.matmul(q, k.transpose(-1, -2)) * scale, dim=-1), v)


@torch.library.custom_op("snowlo::attention", mutates_args=())
def _fused_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> torch.Tensor:
    """(B, L, d) x (B, S, d) x (B, S, d_v) -> (B, L, d_v): ``attention`` as one opaque op, for export only."""
    return _attention_math(q, k, v, scale)


@_fused_attention.register_fake
def _(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> torch.Tensor:
    return q.new_empty((q.shape[0], q.shape[1], v.shape[2]))


_FUSED_EXPORT = False


@contextlib.contextmanager
def fused_attention_export():
    """Trace each ``attention(..., fuse_on_export=True)`` as one ``snowlo::attention`` node (the exporter's ``attention="fused"``)."""
    global _FUSED_EXPORT
    before, _FUSED_EXPORT = _FUSED_EXPORT, True
    try:
        yield
    finally:
        _FUSED_EXPORT = before


class MLP(nn.Sequential):
    """Shared per-point MLP (a 1x1 convolution in channels-last form) with LeakyReLU after each layer."""

    def __init__(self, widths: tuple[int, ...] | list[int], slope: float, last_activation: bool = True):
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(widths, widths[1:])):
            layers.append(nn.Linear(a, b))
            if last_activation or i < len(widths) - 2:
                layers.append(nn.LeakyReLU(slope))
        super().__init__(*layers)


class PointConv(nn.Module):
    """PointConv (Wu et al. 2019) in its efficient form: out = Linear(sum_k [f_k, rel_k] WeightNet(rel_k)^T).

    ``features`` (B, N, k, C_in) are neighbour features, ``rel`` (B, N, k, 3) neighbour minus centre.
    The relative position is appended to the features, as in PointConv; the sum over k is taken for
    the two parts apart and ``linear``'s weight split to match, which is the same map without
    materialising the (B, N, k, C_in + 3) concatenation.
    """

    def __init__(self, in_channels: int, out_channels: int, weightnet_width: int, slope: float):
        super().__init__()
        self.in_channels = in_channels
        self.weightnet = MLP((3, 8, weightnet_width), slope)
        self.linear = nn.Linear((in_channels + 3) * weightnet_width, out_channels)
        self.act = nn.LeakyReLU(slope)

    def forward(self, features: torch.Tensor, rel: torch.Tensor) -> torch.Tensor:
        mixing = self.weightnet(rel)  # (B, N, k, W)
        width = mixing.shape[-1]
        w_features, w_rel = self.linear.weight.split([self.in_channels * width, 3 * width], dim=1)
        agg_features = torch.matmul(features.transpose(-1, -2), mixing).flatten(-2)  # (B, N, C_in * W)
        agg_rel = torch.matmul(rel.transpose(-1, -2), mixing).flatten(-2)  # (B, N, 3 * W)
        return self.act(nn.functional.linear(agg_features, w_features, self.linear.bias) + nn.functional.linear(agg_rel, w_rel))


def upsample_idw(fine_xyz: torch.Tensor, coarse_xyz: torch.Tensor, up_idx: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Inverse-distance interpolation of coarse ``values`` at fine points from their 3 nearest coarse points."""
    nbr = gather(coarse_xyz, up_idx)  # (B, N, 3, 3)
    dist = torch.linalg.vector_norm(nbr - fine_xyz.unsqueeze(2), dim=-1).clamp_min(1e-8)
    w = 1.0 / dist
    w = w / w.sum(dim=-1, keepdim=True)
    return (gather(values, up_idx) * w.unsqueeze(-1)).sum(dim=2)


def init_weights(module: nn.Module) -> None:
    """PyTorch's own nn.Linear default (Kaiming-uniform with a = sqrt(5), i.e. bound 1/sqrt(fan_in)) with
    zero biases, applied explicitly so that it is deterministic under torch.manual_seed."""
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv1d, nn.Conv2d)):
            nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5))
            if m.bias is not None:
                nn.init.zeros_(m.bias)
