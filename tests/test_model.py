"""The torch network: structure, gradients, training signal, checkpoints."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from snowlo.model import (
    CheckpointError,
    FrameInputs,
    ModelConfig,
    SnowLO,
    load_checkpoint,
    point_to_plane_loss,
    save_checkpoint,
)

from .conftest import pair_frames, se3


def _inputs(cfg, motion=None, seed=0):
    src, tgt = pair_frames(cfg, se3(rz=0.02, t=(0.6, 0.1, 0.0)) if motion is None else motion, seed)
    return FrameInputs.from_frames([src]), FrameInputs.from_frames([tgt])


def _assert_proper_rotations(poses):
    for pose in poses:
        r = pose[:, :3, :3]
        eye = torch.eye(3, dtype=r.dtype).expand_as(r)
        assert torch.allclose(r.transpose(1, 2) @ r, eye, atol=1e-9)
        assert torch.allclose(torch.linalg.det(r), torch.ones(r.shape[0], dtype=r.dtype), atol=1e-9)
        assert torch.equal(pose[:, 3], torch.tensor([[0, 0, 0, 1]], dtype=pose.dtype).expand(r.shape[0], 4))


def test_forward_gives_proper_rotations_at_every_level(small_cfg):
    torch.manual_seed(0)
    model = SnowLO(small_cfg).eval()
    src, tgt = _inputs(small_cfg)
    with torch.no_grad():
        out = model(src, tgt)
    assert len(out.level_poses) == 4 and out.pose is out.level_poses[0]
    _assert_proper_rotations(out.level_poses)
    for l, n in enumerate(small_cfg.points_per_level):
        assert out.scene_flow[l].shape == (1, n, 3)
        assert out.weights[l].shape == (1, n)
        assert out.weights[l].min() >= 0 and out.weights[l].max() <= 1


def test_batched_forward_equals_single_pairs(small_cfg):
    torch.manual_seed(0)
    model = SnowLO(small_cfg).eval()
    pairs = [pair_frames(small_cfg, se3(rz=0.01 * s, t=(0.5, 0, 0)), seed=s) for s in (1, 2)]
    batch_src = FrameInputs.from_frames([p[0] for p in pairs])
    batch_tgt = FrameInputs.from_frames([p[1] for p in pairs])
    with torch.no_grad():
        batched = model(batch_src, batch_tgt).pose
        for b, (s, t) in enumerate(pairs):
            single = model(FrameInputs.from_frames([s]), FrameInputs.from_frames([t])).pose[0]
            torch.testing.assert_close(batched[b], single, atol=1e-6, rtol=0)


def test_every_parameter_receives_a_gradient(small_cfg):
    torch.manual_seed(0)
    model = SnowLO(small_cfg)
    src, tgt = _inputs(small_cfg)
    out = model(src, tgt)
    loss = point_to_plane_loss(out.level_poses, src.xyz, tgt.xyz, tgt.normals, model.neighbour_search)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0]
    assert not missing, f"no gradient for: {missing}"


def test_optimiser_steps_on_one_pair_lower_the_loss(small_cfg):
    torch.manual_seed(0)
    model = SnowLO(small_cfg)
    src, tgt = _inputs(small_cfg, se3(rz=0.03, t=(0.8, 0.2, 0.0)))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, betas=(0.9, 0.99), weight_decay=1e-5)
    losses = []
    for _ in range(15):
        opt.zero_grad()
        out = model(src, tgt)
        loss = point_to_plane_loss(out.level_poses, src.xyz, tgt.xyz, tgt.normals, model.neighbour_search)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert min(losses[-3:]) < 0.8 * losses[0], losses


@pytest.mark.parametrize(
    "switches",
    [dict(use_psm=False, use_mpwp=False, use_mask=False), dict(use_psm=True, use_mpwp=False), dict(use_psm=False, use_mpwp=True), dict(use_mask=False)],
)
def test_ablation_switches(small_cfg, switches):
    cfg = dataclasses.replace(small_cfg, **switches)
    torch.manual_seed(0)
    model = SnowLO(cfg).eval()
    assert (model.encoder.ppwp.psm is not None) == cfg.use_psm
    assert (model.encoder.ppwp.mpwp is not None) == cfg.use_mpwp
    src, tgt = _inputs(cfg)
    with torch.no_grad():
        out = model(src, tgt)
    _assert_proper_rotations(out.level_poses)
    w0 = out.weights[0][0]
    if not (cfg.use_psm or cfg.use_mpwp):  # baseline: weight = mask (all ones when the mask is off)
        want = src.mask[0] if cfg.use_mask else torch.ones_like(w0)
        torch.testing.assert_close(w0, want)


def test_mask_zeroes_weights_of_dim_points(small_cfg):
    torch.manual_seed(0)
    model = SnowLO(small_cfg).eval()
    src, tgt = _inputs(small_cfg)
    src.mask[0, :50] = 0.0
    with torch.no_grad():
        w = model.encode(src).weights[0][0]
    assert (w[:50] == 0).all()


def test_uncovered_points_get_the_configured_weight(small_cfg):
    cfg = dataclasses.replace(small_cfg, uncovered_weight=0.25, use_mask=False)
    torch.manual_seed(0)
    model = SnowLO(cfg).eval()
    src, _ = _inputs(cfg)
    covered = torch.zeros(cfg.points_per_level[0], dtype=torch.bool)
    covered[src.patch_idx[0].reshape(-1)] = True
    assert (~covered).any(), "test needs uncovered points"
    with torch.no_grad():
        w = model.encode(src).weights[0][0]
    assert torch.all(w[~covered] == 0.25)
    assert torch.all(w[covered] != 0.25)


# ---------- checkpoints ----------
def test_checkpoint_round_trip_is_bit_exact(tmp_path, small_cfg):
    torch.manual_seed(3)
    model = SnowLO(small_cfg).eval()
    path = save_checkpoint(model, tmp_path / "m.pt")
    raw = torch.load(path, weights_only=True)
    assert set(raw) == {"format", "config", "state_dict", "meta"}
    assert {"snowlo_version", "torch_version", "created"} <= set(raw["meta"])
    loaded = load_checkpoint(path)
    assert loaded.config == small_cfg
    src, tgt = _inputs(small_cfg)
    with torch.no_grad():
        a, b = model(src, tgt), loaded(src, tgt)
    for x, y in zip(a.level_poses + a.scene_flow, b.level_poses + b.scene_flow):
        assert torch.equal(x, y)


def test_checkpoint_errors_name_the_file_and_problem(tmp_path, small_cfg):
    model = SnowLO(small_cfg)
    good = save_checkpoint(model, tmp_path / "good.pt")
    raw = torch.load(good, weights_only=True)

    bad_keys = dict(raw, state_dict=dict(raw["state_dict"]))
    first = next(iter(bad_keys["state_dict"]))
    del bad_keys["state_dict"][first]
    bad_keys["state_dict"]["extra.weight"] = torch.zeros(1)
    shape_key = "flow_heads.0.to_flow.weight"
    bad_keys["state_dict"][shape_key] = torch.zeros(2, 2)
    torch.save(bad_keys, tmp_path / "keys.pt")
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(tmp_path / "keys.pt")
    msg = str(e.value)
    assert "keys.pt" in msg and f"missing key: {first}" in msg and "unexpected key: extra.weight" in msg
    assert f"shape mismatch: {shape_key}" in msg

    torch.save(dict(raw, format="snowlo-checkpoint/99"), tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match=r"future\.pt: unknown checkpoint format 'snowlo-checkpoint/99'"):
        load_checkpoint(tmp_path / "future.pt")

    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match=r"junk\.pt: not a snowlo checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")

    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match=r"other\.pt: not a snowlo checkpoint"):
        load_checkpoint(tmp_path / "other.pt")

    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.pt")


def test_config_round_trip_and_validation():
    cfg = ModelConfig()
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.points_per_level == (8192, 2048, 512, 128) and cfg.feature_widths == (32, 64, 128, 256)
    assert (cfg.grouping_k, cfg.cost_volume_k, cfg.flow_k) == (12, 16, 9)
    with pytest.raises(ValueError, match="unknown ModelConfig fields: bogus"):
        ModelConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="points_per_level"):
        ModelConfig(points_per_level=(100, 200, 50, 10))
    assert ModelConfig(patch_size=64).config_hash() != cfg.config_hash()


@pytest.mark.slow
def test_default_configuration_on_two_8192_point_frames():
    cfg = ModelConfig()
    torch.manual_seed(0)
    model = SnowLO(cfg).eval()
    motion = se3(rz=0.02, t=(0.9, 0.05, 0.0))
    src, tgt = _inputs(cfg, motion)
    assert src.xyz.shape == (1, 8192, 3)
    with torch.no_grad():
        out = model(src, tgt)
    _assert_proper_rotations(out.level_poses)
    for l, n in enumerate((8192, 2048, 512, 128)):
        assert out.scene_flow[l].shape == (1, n, 3) and torch.isfinite(out.scene_flow[l]).all()
    assert np.isfinite(out.pose.numpy()).all()
