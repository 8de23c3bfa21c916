"""SnowLO, the snowy-weather unsupervised LiDAR odometry network (paper section III), module by module.

Encoder (per frame, exported as one graph)
  FeaturePyramid   normals -> input conv -> non-local block at l0 -> PointConv down to l1..l3 (III-A)
  PSM              Moran's I per patch -> MLP -> [0, 1], repeated to the patch's points (eq. sp)
  MPWP             self-attention in patch, cross-attention with [F_pf, I, R], PrePool, PostPool (eq. weight)
  PPWP             intensity mask M and MPWP; W = SP * M * W_pp at l0, carried to l1..l3 by FPS (eq. gf2)
Pose estimator (per pair, coarse to fine l = 3..0)
  FlowHead         cost volume between warped P_l and Q_l, scene flow SF_l (exported per level)
  solve            D_l = P_l + SF_l; weighted point-to-plane (eqs. warpflow, svd); T = dT_l T (eq. svd2)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..runtime.config import ModelConfig
from ..runtime.graphs import ENCODER_INPUTS
from .distributed import autocast
from .inputs import FrameInputs
from .layers import MLP, PointConv, attention, gather, gather_scalar, init_weights, scatter_max, upsample_idw
from .neighbours import NeighbourSearch, TorchKnn
from .solver import rotate_vectors, solve_point_to_plane, transform_points


def attention_norm(channels: int, prenorm: bool) -> nn.Module:
    """LayerNorm before an attention's projections (``attention_prenorm``), else the identity."""
    return nn.LayerNorm(channels) if prenorm else nn.Identity()


class NonLocalBlock(nn.Module):
    """Non-local (self-attention) block at l0 with a residual connection.

    ``global``: every l0 point attends to every l0 point. ``superpoint``: keys/values are the l3
    superpoints only (N0 x N3 instead of N0 x N0). ``none``: identity.
    """

    def __init__(self, channels: int, width: int, variant: str, prenorm: bool = True):
        super().__init__()
        self.variant = variant
        if variant != "none":
            self.norm = attention_norm(channels, prenorm)
            self.query, self.value = nn.Linear(channels, width), nn.Linear(channels, width)
            self.key = nn.Linear(channels, width, bias=not prenorm)  # softmax ignores a bias shared by all keys
            self.out = nn.Linear(width, channels)

    def forward(self, x: torch.Tensor, superpoint_idx: torch.Tensor) -> torch.Tensor:
        if self.variant == "none":
            return x
        h = self.norm(x)
        context = gather(h, superpoint_idx) if self.variant == "superpoint" else h
        return x + self.out(attention(self.query(h), self.key(context), self.value(context), fuse_on_export=True))


class FeaturePyramid(nn.Module):
    """Paper III-A: F_0 from normals (input conv + non-local), F_1..F_3 by PointConv down-sampling."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c0, c1 = cfg.normal_conv_widths
        self.input_conv = MLP((3, c0, c1), cfg.leaky_slope)
        self.non_local = NonLocalBlock(c1, cfg.nonlocal_width, cfg.nonlocal_variant, cfg.attention_prenorm)
        self.lift = MLP((c1, cfg.feature_widths[0]), cfg.leaky_slope)
        widths = cfg.feature_widths
        self.down = nn.ModuleList(PointConv(widths[l - 1], widths[l], cfg.weightnet_width, cfg.leaky_slope) for l in (1, 2, 3))

    def forward(self, xyz: list[torch.Tensor], normals: torch.Tensor, group_idx: list[torch.Tensor], superpoint_idx: torch.Tensor) -> list[torch.Tensor]:
        features = [self.lift(self.non_local(self.input_conv(normals), superpoint_idx))]
        for l in (1, 2, 3):
            nbr = group_idx[l - 1]  # level l-1 neighbours of each level l point
            rel = gather(xyz[l - 1], nbr) - xyz[l].unsqueeze(2)
            features.append(self.down[l - 1](gather(features[l - 1], nbr), rel))
        return features


class PSM(nn.Module):
    """Patch Spatial Measure (III-B-1): SP = repeat(MLP(SA)) with MLP(SA) in [0, 1] (eq. sp)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.mlp = nn.Sequential(MLP((1, *cfg.psm_hidden), cfg.leaky_slope), nn.Linear(cfg.psm_hidden[-1], 1), nn.Sigmoid())

    def forward(self, morans_i: torch.Tensor, patch_size: int) -> torch.Tensor:
        score = self.mlp(morans_i.unsqueeze(-1))  # (B, N3, 1)
        return score.expand(-1, -1, patch_size)  # repeat: one value per patch point (B, N3, M)


class MPWP(nn.Module):
    """Multi-modal Point-wise Weight Predictor (III-B-2, Fig. MMPWP): W_pp' per patch point in [0, 1]."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        c, dk = cfg.feature_widths[0], cfg.attention_dk
        # attention_prenorm: F_2, F_gf and the F_pf part of F_group are layer-normed before their projections
        self.norm_patch, self.norm_global, self.norm_point = (attention_norm(c, cfg.attention_prenorm) for _ in range(3))
        # self-attention inside each patch: F_gf = softmax(Q2 K2^T / sqrt(dk)) V2 W_O
        self.w_q2, self.w_k2, self.w_v2 = (nn.Linear(c, dk, bias=False) for _ in range(3))
        self.w_o = nn.Linear(dk, c, bias=False)
        # cross-attention: query F_gf, key/value F_group = group([F_pf, I, R])
        self.w_q = nn.Linear(c, dk, bias=False)
        self.w_k = nn.Linear(c + 2, dk, bias=False)
        self.w_v = nn.Linear(c + 2, dk, bias=False)
        pre = (dk, *cfg.prepool_widths)
        self.pre_pool = nn.Sequential(*_conv_stack(nn.Conv2d, pre, cfg.leaky_slope))
        post = (2 * pre[-1], *cfg.postpool_widths)
        self.post_pool = nn.Sequential(*_conv_stack(nn.Conv1d, post, cfg.leaky_slope), nn.Conv1d(post[-1], 1, 1), nn.Sigmoid())

    def forward(self, point_features: torch.Tensor, intensity: torch.Tensor, distance: torch.Tensor, patch_idx: torch.Tensor) -> torch.Tensor:
        prenorm = self.cfg.attention_prenorm
        f2 = gather(self.norm_patch(point_features), patch_idx)  # F_2 (B, S, M, C), normed per point
        f_gf = self.w_o(attention(self.w_q2(f2), self.w_k2(f2), self.w_v2(f2)))
        if prenorm:  # residual: each point's query keeps its own feature, not only the patch's mean
            f_gf = f_gf + gather(point_features, patch_idx)
        fused_input = torch.cat([self.norm_point(point_features), intensity.unsqueeze(-1), distance.unsqueeze(-1)], -1)
        f_group = gather(fused_input, patch_idx)  # (B, S, M, C + 2): [F_pf, I, R]
        values = self.w_v(f_group)
        f_fused = attention(self.w_q(self.norm_global(f_gf)), self.w_k(f_group), values)  # (B, S, M, dk)
        if prenorm:  # residual: each point's fused feature keeps its own [F_pf, I, R]
            f_fused = f_fused + values
        # PrePool: Conv2d over (patch, point); pool the patch; PostPool: Conv1d over its points
        x = self.pre_pool(f_fused.permute(0, 3, 1, 2))  # (B, C', S, M)
        pooled = x.amax(dim=-1, keepdim=True).expand_as(x)
        x = torch.cat([x, pooled], 1)
        b, c, s, m = x.shape
        w = self.post_pool(x.permute(0, 2, 1, 3).reshape(b * s, c, m))  # (B*S, 1, M)
        return w.reshape(b, s, m)


class PPWP(nn.Module):
    """Patch Point Weight Predictor with PSM: W = SP * M * W_pp at l0 (eq. gf2), scatter-max back to l0."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.psm = PSM(cfg) if cfg.use_psm else None
        self.mpwp = MPWP(cfg) if cfg.use_mpwp else None

    def forward(self, xyz0, features0, intensity, mask, morans_i, patch_idx) -> torch.Tensor:
        cfg = self.cfg
        n0 = xyz0.shape[1]
        mask = mask if cfg.use_mask else torch.ones_like(mask)
        if self.psm is None and self.mpwp is None:
            return mask  # the paper's baseline row: every kept point weighs 1
        patch_weight = torch.ones_like(patch_idx, dtype=xyz0.dtype)
        if self.psm is not None:
            patch_weight = patch_weight * self.psm(morans_i, cfg.patch_size)
        if self.mpwp is not None:
            intensity_n = intensity / intensity.amax(dim=1, keepdim=True).clamp_min(1e-12)
            distance = torch.linalg.vector_norm(xyz0, dim=-1) / cfg.range_scale
            patch_weight = patch_weight * self.mpwp(features0, intensity_n, distance, patch_idx)
        # SP and W_pp share the patch layout, so their per-slot product scatters as one
        weight = scatter_max(patch_weight, patch_idx, n0)
        covered = scatter_max(torch.ones_like(patch_weight), patch_idx, n0)
        weight = torch.where(covered > 0, weight, torch.full_like(weight, cfg.uncovered_weight))
        return weight * mask


class Encoder(nn.Module):
    """Per-frame graph: features F_l and weights W_l at every level (inputs: ENCODER_INPUTS)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.pyramid = FeaturePyramid(cfg)
        self.ppwp = PPWP(cfg)

    def forward(self, xyz, normals, intensity, mask, morans_i, fps_idx1, fps_idx2, fps_idx3, group_idx1, group_idx2, group_idx3, patch_idx):
        fps = (fps_idx1, fps_idx2, fps_idx3)
        level_xyz = [xyz]
        for idx in fps:
            level_xyz.append(gather(level_xyz[-1], idx))
        superpoints = gather_scalar(gather_scalar(fps_idx1, fps_idx2), fps_idx3)  # l3 points as l0 indices
        features = self.pyramid(level_xyz, normals, [group_idx1, group_idx2, group_idx3], superpoints)
        weights = [self.ppwp(xyz, features[0], intensity, mask, morans_i, patch_idx)]
        for idx in fps:  # W at l1..l3 through the FPS indices (III-B-2, last paragraph)
            weights.append(gather_scalar(weights[-1], idx))
        return (*features, *weights)


class CostVolume(nn.Module):
    """PointPWC-style cost volume: for each warped P_l point, its k nearest Q_l points.

    cost = sum_k WeightNet(q_k - p) * MLP([F_p, F_qk, q_k - p]). The MLP's first layer is linear in
    its three parts, so it is applied to F_p once per source point and to F_q once per target point
    before the gather (its weight split by columns), and its part for q_k - p splits the same way
    into one term per point: the same map, without the (B, N, k, 2C + 3) concatenation, a matrix
    product over it, or a (B, N, k, C) pass for each part.
    """

    def __init__(self, channels: int, slope: float):
        super().__init__()
        self.channels = channels
        self.mlp = MLP((2 * channels + 3, channels, channels), slope)
        self.weightnet = MLP((3, 8, channels), slope)

    def forward(self, source_xyz, source_features, target_xyz, target_features, knn_idx):
        rel = gather(target_xyz, knn_idx) - source_xyz.unsqueeze(2)  # (B, N, k, 3)
        first = self.mlp[0]
        w_source, w_target, w_rel = first.weight.split([self.channels, self.channels, 3], dim=1)
        # W_rel (q_k - p) = W_rel q_k - W_rel p: each part joins its own point's term before the gather
        source_part = nn.functional.linear(source_features, w_source, first.bias) - nn.functional.linear(source_xyz, w_rel)  # (B, N, C)
        target_part = nn.functional.linear(target_features, w_target) + nn.functional.linear(target_xyz, w_rel)  # (B, M, C)
        hidden = source_part.unsqueeze(2) + gather(target_part, knn_idx)  # (B, N, k, C)
        for layer in list(self.mlp)[1:]:
            hidden = layer(hidden)
        return (self.weightnet(rel) * hidden).sum(dim=2)


class FlowHead(nn.Module):
    """One level's flow-head graph: cost volume + scene flow SF_l, fed with the up-sampled coarser state."""

    def __init__(self, cfg: ModelConfig, level: int):
        super().__init__()
        c, f = cfg.feature_widths[level], cfg.flow_widths[level]
        self.has_coarse = level < 3
        coarse = 3 + cfg.flow_widths[level + 1] if self.has_coarse else 0
        self.cost_volume = CostVolume(c, cfg.leaky_slope)
        self.pointconv = PointConv(2 * c + coarse, f, cfg.weightnet_width, cfg.leaky_slope)
        self.mlp = MLP((f, f), cfg.leaky_slope)
        self.to_flow = nn.Linear(f, 3)

    def forward(self, source_xyz, source_features, target_xyz, target_features, knn_idx, flow_idx,
                up_idx=None, coarse_xyz=None, coarse_flow=None, coarse_features=None):  # fmt: skip
        x = [source_features, self.cost_volume(source_xyz, source_features, target_xyz, target_features, knn_idx)]
        if self.has_coarse:
            x.append(upsample_idw(source_xyz, coarse_xyz, up_idx, coarse_flow))
            x.append(upsample_idw(source_xyz, coarse_xyz, up_idx, coarse_features))
        x = torch.cat(x, -1)
        rel = gather(source_xyz, flow_idx) - source_xyz.unsqueeze(2)
        hidden = self.mlp(self.pointconv(gather(x, flow_idx), rel))
        return self.to_flow(hidden), hidden


@dataclass
class Encoded:
    """A frame after the encoder: per-level points, normals, features and weights."""

    xyz: list[torch.Tensor]
    normals: list[torch.Tensor]
    features: list[torch.Tensor]
    weights: list[torch.Tensor]


@dataclass
class Estimate:
    """Output of a pair. ``level_poses[l]``: the pose composed down to level l (T_l ... T_3), float64."""

    pose: torch.Tensor  # (B, 4, 4) = level_poses[0]
    level_poses: list[torch.Tensor]
    scene_flow: list[torch.Tensor]  # SF_l per level (B, N_l, 3)
    weights: list[torch.Tensor]  # W_l of the source per level


class SnowLO(nn.Module):
    def __init__(self, config: ModelConfig | None = None, neighbour_search: NeighbourSearch | None = None):
        super().__init__()
        self.config = config or ModelConfig()
        self.encoder = Encoder(self.config)
        self.flow_heads = nn.ModuleList(FlowHead(self.config, l) for l in range(4))
        self.neighbour_search: NeighbourSearch = neighbour_search or TorchKnn()
        # training with --amp: the encoder and flow heads run under autocast in this dtype; points,
        # kNN, the solve (float64) and the loss stay in full precision, outside it
        self.autocast_dtype: torch.dtype | None = None
        init_weights(self)
        for head in self.flow_heads:  # start near zero flow so an untrained model is near identity
            nn.init.uniform_(head.to_flow.weight, -1e-3, 1e-3)

    def encode(self, frame: FrameInputs) -> Encoded:
        with autocast(frame.xyz.device, self.autocast_dtype):
            out = [o.float() for o in self.encoder(*frame.select(ENCODER_INPUTS))]
        idx = [frame.fps_idx1, frame.fps_idx2, frame.fps_idx3]
        xyz, normals = [frame.xyz], [frame.normals]
        for i in idx:
            xyz.append(gather(xyz[-1], i))
            normals.append(gather(normals[-1], i))
        return Encoded(xyz, normals, list(out[:4]), list(out[4:]))

    def estimate(self, source: Encoded, target: Encoded, source_inputs: FrameInputs, initial: torch.Tensor | None = None) -> Estimate:
        """Coarse to fine pose of source in target's frame (paper III-C), from ``initial`` (B, 4, 4)
        (the runtime's constant-velocity prior) or the identity."""
        batch = source.xyz[0].shape[0]
        pose = torch.eye(4, dtype=torch.float64, device=source.xyz[0].device).repeat(batch, 1, 1)
        if initial is not None:
            pose = initial.to(pose).expand_as(pose).clone()
        level_poses, flows = [None] * 4, [None] * 4
        coarse: tuple = ()
        for l in (3, 2, 1, 0):
            warped = transform_points(pose, source.xyz[l])  # P_l^warp (eq. svd2), float64
            normals = rotate_vectors(pose, source.normals[l])
            knn_idx = self.neighbour_search(target.xyz[l], warped.float(), self.config.cost_volume_k)
            with autocast(warped.device, self.autocast_dtype):
                flow, flow_features = self.flow_heads[l](
                    warped.float(), source.features[l], target.xyz[l], target.features[l],
                    knn_idx, source_inputs.flow_idx(l), *coarse,
                )  # fmt: skip
            flow, flow_features = flow.float(), flow_features.float()
            pseudo_target = warped + flow.double()  # D_l = P_l + SF_l (eq. warpflow)
            delta = solve_point_to_plane(warped, pseudo_target, normals, source.weights[l])  # eq. svd
            pose = delta @ pose  # R^l = dR R^{l+1}, t^l = dR t^{l+1} + dt
            rewarped = transform_points(delta, warped)
            if l > 0:  # the flow the rigid residual did not explain, for the next finer level
                coarse = (source_inputs.up_idx(l - 1), rewarped.float(), (pseudo_target - rewarped).float(), flow_features)
            level_poses[l], flows[l] = pose, flow
        return Estimate(pose, level_poses, flows, source.weights)

    def forward(self, source: FrameInputs, target: FrameInputs, initial: torch.Tensor | None = None) -> Estimate:
        return self.estimate(self.encode(source), self.encode(target), source, initial)

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())


def _conv_stack(conv: type, widths: tuple[int, ...], slope: float) -> list[nn.Module]:
    layers: list[nn.Module] = []
    for a, b in zip(widths, widths[1:]):
        layers += [conv(a, b, 1), nn.LeakyReLU(slope)]
    return layers
