"""The network's building blocks against slow literal formulas (the fast forms split weights and gather rows)."""

from __future__ import annotations

import torch
from torch import nn

from snowlo.model.layers import PointConv, gather
from snowlo.model.network import CostVolume


def test_gather_matches_a_literal_per_batch_index():
    torch.manual_seed(0)
    values = torch.randn(3, 11, 5)
    index = torch.randint(0, 11, (3, 4, 6))
    literal = torch.stack([values[b][index[b]] for b in range(3)])
    assert torch.equal(gather(values, index), literal)


def test_pointconv_equals_the_concatenated_form():
    # PointConv: Linear(flatten(sum_k [f_k, rel_k] WeightNet(rel_k)^T)), written with the concatenation
    torch.manual_seed(1)
    conv = PointConv(20, 24, 8, 0.1)
    features, rel = torch.randn(2, 50, 9, 20), torch.randn(2, 50, 9, 3)
    mixed = torch.matmul(torch.cat([features, rel], -1).transpose(-1, -2), conv.weightnet(rel))
    literal = nn.functional.leaky_relu(conv.linear(mixed.flatten(-2)), 0.1)
    torch.testing.assert_close(conv(features, rel), literal, rtol=1e-5, atol=1e-5)


def test_cost_volume_equals_the_mlp_over_concatenated_pairs():
    # sum_k WeightNet(q_k - p) * MLP([F_p, F_qk, q_k - p]), neighbour by neighbour
    torch.manual_seed(2)
    volume = CostVolume(16, 0.1)
    sx, sf, tx, tf = torch.randn(2, 40, 3), torch.randn(2, 40, 16), torch.randn(2, 30, 3), torch.randn(2, 30, 16)
    idx = torch.randint(0, 30, (2, 40, 7))
    literal = torch.zeros(2, 40, 16)
    for b in range(2):
        for i in range(40):
            for j in idx[b, i]:
                rel = tx[b, j] - sx[b, i]
                literal[b, i] += volume.weightnet(rel) * volume.mlp(torch.cat([sf[b, i], tf[b, j], rel]))
    torch.testing.assert_close(volume(sx, sf, tx, tf, idx), literal, rtol=1e-5, atol=1e-5)
    # the q_k - p term is split into one per point: at a LiDAR's ranges (both clouds 30 m out, the
    # same relative positions) the difference of the two float32 terms still gives the same volume
    far = torch.tensor([30.0, -20.0, 1.5])
    torch.testing.assert_close(volume(sx + far, sf, tx + far, tf, idx), literal, rtol=1e-4, atol=1e-4)
