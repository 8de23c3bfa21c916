"""Training on tiny configurations: the loss falls, checkpoints per epoch, exact resume."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from snowlo.model import ModelConfig, load_checkpoint, read_checkpoint
from snowlo.model.train import TrainConfig, train
from snowlo.sim.simulator import SimConfig, write_sequence

TINY = ModelConfig.small()
FAST = TrainConfig(epochs=2, batch_size=2, pairs_per_epoch=4, frame_skips=(1, 2), workers=0, seed=3)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    return (
        write_sequence(root / "a", SimConfig(frames=6, snow="none", seed=31)),
        write_sequence(root / "val", SimConfig(frames=4, snow="none", seed=32)),
    )


def test_resume_reproduces_the_uninterrupted_run(data, tmp_path):
    seq, val = data
    full = train([seq], tmp_path / "full", TINY, FAST, val_data=val)
    assert [h.epoch for h in full] == [1, 2] and all(len(h.step_losses) == 2 for h in full)
    assert all(h.val_ate == h.val_ate and h.val_aligned_ate == h.val_aligned_ate for h in full)  # validation ran (not NaN)
    first = train([seq], tmp_path / "split", TINY, dataclasses.replace(FAST, epochs=1))
    resumed = train([seq], tmp_path / "split", resume=True, epochs=2)
    assert [h.step_losses for h in resumed] == [h.step_losses for h in full]  # the same loss curve, bit for bit
    a, b = load_checkpoint(tmp_path / "full" / "last.pt").state_dict(), load_checkpoint(tmp_path / "split" / "last.pt").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert first[0].step_losses == full[0].step_losses
    for name in ("epoch_001.pt", "epoch_002.pt", "last.pt", "train_log.csv"):
        assert (tmp_path / "split" / name).exists()
    log = (tmp_path / "full" / "train_log.csv").read_text().splitlines()
    assert log[0].startswith("epoch,train_loss,lr") and log[0].endswith(",val_prior_ate_m,val_loss,val_step_m,skipped_steps") and len(log) == 3


def test_training_refuses_to_reuse_a_run_folder(data, tmp_path):
    seq, _ = data
    train([seq], tmp_path / "run", TINY, dataclasses.replace(FAST, epochs=1, pairs_per_epoch=2))
    with pytest.raises(FileExistsError, match="pass --resume"):
        train([seq], tmp_path / "run", TINY, FAST)
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train([seq], tmp_path / "other", TINY, FAST, resume=True)


def test_loss_falls_on_a_small_sequence(data, tmp_path):
    seq, _ = data
    cfg = TrainConfig(epochs=6, batch_size=2, pairs_per_epoch=4, frame_skips=(1,), workers=0, seed=0, prior_share=0.0)
    history = train([seq], tmp_path / "fall", TINY, cfg)
    assert history[-1].train_loss < history[0].train_loss


def test_fine_tuning_starts_from_the_given_weights(data, tmp_path):
    seq, _ = data
    torch.manual_seed(5)
    from snowlo.model import SnowLO, save_checkpoint

    start = save_checkpoint(SnowLO(TINY), tmp_path / "start.pt")
    cfg = dataclasses.replace(FAST, epochs=1, pairs_per_epoch=2, batch_size=1)
    tuned = train([seq], tmp_path / "tune", None, dataclasses.replace(cfg, lr=0.0, weight_decay=0.0), init=start)
    a, b = load_checkpoint(start).state_dict(), load_checkpoint(tmp_path / "tune" / "last.pt").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)  # lr 0: the weights are exactly the initial ones
    assert len(tuned) == 1
    # another N0 (no weight depends on it) is a fine-tune the checkpoint records; another width is not
    denser = dataclasses.replace(TINY, points_per_level=tuple(2 * n for n in TINY.points_per_level))
    train([seq], tmp_path / "denser", denser, cfg, init=start)
    assert load_checkpoint(tmp_path / "denser" / "last.pt").config == denser
    with pytest.raises(ValueError, match="but for points_per_level"):
        train([seq], tmp_path / "wider", dataclasses.replace(TINY, weightnet_width=TINY.weightnet_width + 1), cfg, init=start)


def test_non_finite_steps_are_skipped_without_an_update_and_a_diverged_run_stops_by_name(data, tmp_path):
    from snowlo.model import SnowLO, save_checkpoint
    from snowlo.model.train import TrainingDiverged

    seq, _ = data
    torch.manual_seed(6)
    broken = SnowLO(TINY)
    with torch.no_grad():  # one weight at the edge of float32: every forward overflows, as in a run that has diverged
        broken.flow_heads[3].to_flow.bias[0] = 3e38
    start = save_checkpoint(broken, tmp_path / "broken.pt")
    cfg = dataclasses.replace(FAST, epochs=1, pairs_per_epoch=6, batch_size=1, max_skipped_steps=3)
    with pytest.raises(TrainingDiverged, match=r"epoch 1, step 3: 3 steps in a row gave a non-finite loss or gradient"):
        train([seq], tmp_path / "run", None, cfg, init=start)
    assert not (tmp_path / "run" / "last.pt").exists()  # no epoch finished, nothing written over
    # with room for them, the skipped steps are counted and no weight moved (a NaN update would spread everywhere)
    history = train([seq], tmp_path / "run2", None, dataclasses.replace(cfg, max_skipped_steps=10), init=start)
    assert history[0].skipped_steps == 6 and not np.isfinite(history[0].train_loss)
    after = load_checkpoint(tmp_path / "run2" / "last.pt").state_dict()
    assert all(torch.equal(v, after[k]) for k, v in broken.state_dict().items())
    assert (tmp_path / "run2" / "train_log.csv").read_text().splitlines()[0].endswith(",skipped_steps")


def _tiny_config_file(path, batch_size: int) -> str:
    import json

    tables = {"model": dataclasses.asdict(TINY), "train": dataclasses.asdict(dataclasses.replace(FAST, epochs=1, batch_size=batch_size, frame_skips=(1,)))}
    path.write_text(json.dumps(tables))
    return str(path)


@pytest.mark.slow
def test_two_processes_train_as_one_with_twice_the_batch_and_resume(data, tmp_path):
    # torchrun, 2 CPU processes (DDP over gloo), batch 1 each == 1 process, batch 2: every step sees the same pairs
    import subprocess
    import sys

    from snowlo.export import export_model

    seq, _ = data
    config = _tiny_config_file(tmp_path / "tiny.json", batch_size=1)
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "-m", "snowlo", "train", str(seq), "--config", config]
    for extra in ((), ("--resume", "--epochs", "2")):
        done = subprocess.run([*torchrun, "--out", str(tmp_path / "ddp"), "--device", "cpu", *extra], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-3000:]
    one = train([seq], tmp_path / "one", TINY, dataclasses.replace(FAST, epochs=2, batch_size=2, frame_skips=(1,)))
    ddp = load_checkpoint(tmp_path / "ddp" / "last.pt")
    a, b = ddp.state_dict(), load_checkpoint(tmp_path / "one" / "last.pt").state_dict()
    # float rounding of the gradient all-reduce only: AdamW divides each gradient by its running RMS, so where
    # a gradient is near its rounding level that rounding moves the weight by a fraction of lr (1e-3) per step;
    # 3e-5 after 8 steps on an AVX2 CPU (AVX-512: under 1e-5). The epoch losses must still agree to 1e-5 (below)
    assert max((a[k] - b[k]).abs().max().item() for k in a) < 2e-4
    log = (tmp_path / "ddp" / "train_log.csv").read_text().splitlines()
    assert len(log) == 3 and [float(row.split(",")[1]) for row in log[1:]] == pytest.approx([h.train_loss for h in one], rel=1e-5)
    assert not list((tmp_path / "ddp").glob("*.tmp*"))  # rank 0 alone wrote, atomically
    export_model(tmp_path / "ddp" / "last.pt", tmp_path / "model")  # the distributed checkpoint deploys
    assert (tmp_path / "model" / "manifest.json").is_file()


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (("--device", "cuda"), "no CUDA device is available to torch"),
        (("--device", "tpu"), "expected auto, cpu, cuda or cuda:N"),
        (("--device", "cpu", "--amp", "fp16"), "--amp fp16 is for CUDA devices"),
        (("--amp", "fp8"), "expected one of off, bf16, fp16"),
    ],
)
def test_device_and_precision_mistakes_are_one_line_errors(data, tmp_path, option, message):
    from .conftest import run_cli

    if option[:2] == ("--device", "cuda") and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    seq, _ = data
    result = run_cli("train", str(seq), "--out", str(tmp_path / "run"), *option)
    assert result.returncode == 2 and message in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_mixed_precision_runs_the_networks_in_bf16_and_the_geometry_in_float64(data):
    from snowlo.model import SnowLO
    from snowlo.model.inputs import FrameInputs
    from snowlo.model.pairs import PairDataset
    from snowlo.runtime.sources import open_sequence

    seq, _ = data
    torch.manual_seed(0)
    model = SnowLO(TINY)
    pair = PairDataset([open_sequence(seq)], TINY)[0]
    source, target = FrameInputs.from_frames([pair.source]), FrameInputs.from_frames([pair.target])
    full = model(source, target)
    model.autocast_dtype = torch.bfloat16
    mixed = model(source, target)
    assert mixed.pose.dtype == torch.float64 and all(w.dtype == torch.float32 for w in mixed.weights)
    assert not torch.equal(mixed.scene_flow[0], full.scene_flow[0])  # autocast is on: the networks ran in bf16
    torch.testing.assert_close(mixed.pose, full.pose, atol=2e-3, rtol=0)  # ... and the pose barely moves


def test_profile_steps_prints_the_training_throughput(data, tmp_path):
    from .conftest import run_cli

    seq, _ = data
    result = run_cli("train", str(seq), "--config", _tiny_config_file(tmp_path / "tiny.json", 2), "--profile-steps", "2", "--device", "cpu")
    assert result.returncode == 0, result.stderr
    assert "pairs_per_second" in result.stdout and "data_wait_share" in result.stdout and not (tmp_path / "training").exists()


def test_pairs_farther_apart_than_max_pair_motion_are_left_out_by_their_ground_truth(data, tmp_path):
    from snowlo.model.pairs import PairDataset, StartPolicy
    from snowlo.runtime.sources import open_sequence

    seq = open_sequence(data[0])
    positions = seq.gt_poses[:, :3, 3]
    every = PairDataset([seq], TINY, skips=(1, 2, 3))
    apart = {pair: float(np.sqrt(((positions[pair[1]] - positions[pair[2]]) ** 2).sum())) for pair in every.pairs}
    limit = float(np.median(list(apart.values())))  # half the pairs, by a literal distance of their poses
    kept = PairDataset([seq], TINY, skips=(1, 2, 3), starts=StartPolicy(prior_share=0.0, max_identity_motion_m=limit))
    assert set(kept.pairs) == {pair for pair, d in apart.items() if d <= limit} and 0 < len(kept) < len(every)
    assert kept.left_out == len(every) - len(kept)
    with pytest.raises(ValueError, match="max_pair_motion_m"):
        PairDataset([seq], TINY, skips=(1,), starts=StartPolicy(prior_share=0.0, max_identity_motion_m=0.0))
    cfg = dataclasses.replace(FAST, frame_skips=(1, 2, 3), max_pair_motion_m=limit, epochs=1, pairs_per_epoch=2, prior_share=0.0)
    with pytest.warns(UserWarning, match=rf"^{kept.left_out} of {len(every)} pairs left out: their scans are over max_pair_motion_m = {limit} m apart, "):
        train([data[0]], tmp_path / "run", TINY, cfg)


def test_ship_checkpoint_keeps_the_weights_and_the_recipe_and_drops_the_optimiser(data, tmp_path):
    seq, _ = data
    train([seq], tmp_path / "run", TINY, dataclasses.replace(FAST, pairs_per_epoch=2))
    script = Path(__file__).resolve().parents[1] / "tools" / "ship_checkpoint.py"
    source, out = tmp_path / "run" / "epoch_001.pt", tmp_path / "shipped.pt"
    command = [sys.executable, str(script), str(source), str(out), "--recipe", "two tiny epochs", "--selected-by", "the first"]
    shipped = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert shipped.returncode == 0, shipped.stderr
    a, b = load_checkpoint(source).state_dict(), load_checkpoint(out).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # bit for bit
    meta = read_checkpoint(out)["meta"]
    assert "training" not in meta and meta["recipe"] == "two tiny epochs" and meta["selected_by"] == "the first"
    history = json.loads(meta["history"])
    assert meta["epochs"] == 1 and [row["epoch"] for row in history] == [1] and meta["source"] == "run/epoch_001.pt"
    assert meta["train_wall_s"] == pytest.approx(history[0]["seconds"], abs=0.1)
    assert out.stat().st_size < source.stat().st_size  # the optimiser state was the rest
    again = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert again.returncode != 0 and "already exists; pass --overwrite" in again.stderr
    shipped_twice = subprocess.run(command[:2] + [str(out), str(tmp_path / "twice.pt")] + command[4:], capture_output=True, text=True, timeout=300)
    assert shipped_twice.returncode != 0 and "not a training checkpoint" in shipped_twice.stderr


def test_pairs_start_from_the_perturbed_previous_step_or_the_identity_the_same_in_every_epoch_replay(data):
    from snowlo.model.pairs import PairDataset, StartPolicy
    from snowlo.runtime.sources import open_sequence

    seq = open_sequence(data[0])
    lidar = seq.gt_poses  # the simulator's calib is the identity: its poses are the LiDAR's
    policy = StartPolicy(prior_share=0.5, noise_m=0.05, noise_deg=0.5, max_identity_motion_m=None)
    pairs = PairDataset([seq], TINY, skips=(1, 2), starts=policy, seed=7)
    starts = {"prior": 0, "identity": 0}
    for epoch in (0, 1, 2):
        for i, (_, src, tgt) in enumerate(pairs.pairs):
            item = pairs[(epoch, i)]
            truth = np.linalg.inv(lidar[tgt]) @ lidar[src]
            np.testing.assert_allclose(item.truth, truth, atol=1e-9)  # the true step: source into target
            if np.array_equal(item.initial, np.eye(4)):
                starts["identity"] += 1
                continue
            starts["prior"] += 1
            skip = src - tgt
            assert tgt - skip >= 0  # a prior needs the step before at the same skip
            previous = np.linalg.inv(lidar[tgt - skip]) @ lidar[tgt]
            error = np.linalg.inv(previous) @ item.initial
            assert 0 < np.linalg.norm(error[:3, 3]) < 0.05 * 6  # within six sigma of the stated noise
            assert np.degrees(np.arccos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1, 1))) < 0.5 * 6
            np.testing.assert_array_equal(pairs[(epoch, i)].initial, item.initial)  # seeded by (seed, epoch, pair)
    assert starts["prior"] > 0 and starts["identity"] > 0
    first_pairs = [i for i, (_, src, tgt) in enumerate(pairs.pairs) if tgt - (src - tgt) < 0]
    assert all(np.array_equal(pairs[(0, i)].initial, np.eye(4)) for i in first_pairs)  # no step before: the identity


def test_the_supervised_pose_loss_is_the_mean_point_distance_to_the_true_motion():
    from snowlo.model.loss import pose_loss

    rng = np.random.default_rng(4)
    xyz = torch.from_numpy(rng.normal(size=(2, 50, 3)).astype(np.float32))
    truth = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    truth[0, :3, 3] = torch.tensor([1.0, 0.0, 0.0])
    truth[1] = float("nan")  # the second pair has no ground truth: it counts 0
    pose = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    pose[0, :3, 3] = torch.tensor([0.4, 0.0, 0.0])
    exact = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    exact[0] = truth[0]
    loss = pose_loss([pose, exact], truth, xyz)
    assert loss.item() == pytest.approx((0.6 + 0.0) / 2)  # level 1: 0.6 m on pair 0, averaged over both pairs; level 2 exact


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_every_config_file_states_every_field_it_relies_on(path):
    import tomllib

    from snowlo.model.train import config_tables

    tables = tomllib.loads(path.read_text())
    assert set(tables) == {"model", "train"}
    assert set(tables["model"]) == {f.name for f in dataclasses.fields(ModelConfig)}
    assert set(tables["train"]) == {f.name for f in dataclasses.fields(TrainConfig)}
    model, train_config = config_tables(path)  # and every value is valid
    assert model is not None and train_config is not None


def test_every_recipe_config_and_ablation_variant_builds_the_network_it_names(tmp_path):
    # the configs the recipe's stages and the ablation train with: a renamed field fails here, not an hour into a run
    import importlib.util

    from snowlo.model import SnowLO
    from snowlo.model.train import config_tables

    root = Path(__file__).resolve().parents[1]
    stages = sorted((root / "configs").glob("recipe*.toml"))
    assert len(stages) == 5
    for path in stages:
        model_cfg, train_cfg = config_tables(path)
        assert model_cfg.nonlocal_variant == "superpoint" and train_cfg.epochs >= 1
    sys.path.insert(0, str(root / "tools"))  # tools/ablation.py imports its neighbour compare_checkpoints
    try:
        spec = importlib.util.spec_from_file_location("ablation", root / "tools" / "ablation.py")
        ablation = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(ablation)
    finally:
        sys.path.remove(str(root / "tools"))
    assert len({ablation.folder_name(v) for v in ablation.VARIANTS}) == 4
    for variant, switches in ablation.VARIANTS.items():
        path = tmp_path / f"{ablation.folder_name(variant)}.json"
        path.write_text(json.dumps(ablation.variant_config(variant, epochs=2)))  # as the tool hands it to snowlo train
        model_cfg, train_cfg = config_tables(path)
        assert train_cfg.epochs == 2 and model_cfg.points_per_level[0] == 4096
        ppwp = SnowLO(model_cfg).encoder.ppwp
        assert (ppwp.psm is not None, ppwp.mpwp is not None, model_cfg.use_mask) == (switches["use_psm"], switches["use_mpwp"], switches["use_mask"])
