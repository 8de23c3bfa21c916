"""Training on tiny configurations: the loss falls, checkpoints per epoch, exact resume."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from snowlo.model import ModelConfig, load_checkpoint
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
    assert log[0].startswith("epoch,train_loss,lr") and log[0].endswith(",val_aligned_r_rel_deg_per_100m,val_aligned_ate_m") and len(log) == 3


def test_training_refuses_to_reuse_a_run_folder(data, tmp_path):
    seq, _ = data
    train([seq], tmp_path / "run", TINY, dataclasses.replace(FAST, epochs=1, pairs_per_epoch=2))
    with pytest.raises(FileExistsError, match="pass --resume"):
        train([seq], tmp_path / "run", TINY, FAST)
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train([seq], tmp_path / "other", TINY, FAST, resume=True)


def test_loss_falls_on_a_small_sequence(data, tmp_path):
    seq, _ = data
    cfg = TrainConfig(epochs=6, batch_size=2, pairs_per_epoch=4, frame_skips=(1,), workers=0, seed=0)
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
