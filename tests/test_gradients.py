"""Every parameter of the default model learns: no zero or vanishing gradient on a real-layout pair,
no collapse of any weight in a short training run (the failure that killed MPWP's attention in the
first shipped checkpoint: near-uniform attention, gradients of 1e-13..1e-17, and Adam's coupled
weight decay shrinking those weights to denormals)."""

from __future__ import annotations

import pytest
import torch

from snowlo.model import ModelConfig, SnowLO
from snowlo.model.health import WEAK, gradient_rms, weak_gradients
from snowlo.model.train import TrainConfig, train
from snowlo.sim.simulator import SimConfig, write_sequence


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return write_sequence(tmp_path_factory.mktemp("grad") / "drive", SimConfig(frames=4, snow="heavy", seed=41))


def gradients_of(config: ModelConfig, drive) -> dict[str, float]:
    torch.manual_seed(0)
    return gradient_rms(SnowLO(config), drive)


@pytest.mark.slow
def test_every_parameter_of_the_default_model_gets_a_gradient_on_a_real_layout_pair(drive):
    rms = gradients_of(ModelConfig(), drive)  # a full hdl64-layout scan, 8192 points at l0
    assert not weak_gradients(rms, WEAK), weak_gradients(rms, WEAK)  # nor even a weak one, at initialisation
    assert any(name.startswith("encoder.ppwp.mpwp.w_q2") for name in rms)  # MPWP's attention is among them


def test_the_checker_sees_the_dead_attention_of_the_architecture_before_the_fix(drive):
    # the same check on the architecture of the first shipped checkpoint: its attention gets no signal
    rms = gradients_of(ModelConfig.small(attention_prenorm=False), drive)
    dead = weak_gradients(rms)
    assert any("mpwp.w_q2" in d for d in dead) and any("non_local.key.bias" in d for d in dead), dead
    assert not weak_gradients(gradients_of(ModelConfig.small(), drive))  # and none with it, on the small model too


@pytest.mark.parametrize(("optimiser", "collapses"), [("adamw", False), ("adam", True)])
def test_no_weight_collapses_in_a_short_run_with_decoupled_weight_decay(drive, tmp_path, optimiser, collapses):
    # strong decay makes 3 steps show what 10^4 steps of the default do: coupled decay (Adam) moves a
    # weight whose loss gradient is tiny by ~lr towards 0 each step; decoupled decay (AdamW) by lr * wd * w
    config = ModelConfig.small(attention_prenorm=False)
    cfg = TrainConfig(epochs=1, batch_size=1, frame_skips=(1,), workers=0, lr=0.01, weight_decay=0.5, optimiser=optimiser)  # 3 pairs
    torch.manual_seed(cfg.seed)
    before = {k: v.clone() for k, v in SnowLO(config).state_dict().items()}  # the run's initial weights (same seed)
    train([drive], tmp_path / "run", config, cfg)
    from snowlo.model import load_checkpoint

    after = load_checkpoint(tmp_path / "run" / "last.pt").state_dict()
    shrunk = [k for k in before if before[k].abs().mean() > 0 and after[k].abs().mean() < 0.5 * before[k].abs().mean()]
    assert bool(shrunk) == collapses, shrunk


def test_the_gate_holds_a_gradient_at_float32_rounding_of_the_median_as_none_and_reports_weak_ones_beside():
    rms = {"a": 1e-2, "b": 2e-2, "c": 1e-2, "weak": 5e-8, "none": 1e-10}  # median 1e-2
    assert [line.split()[0] for line in weak_gradients(rms)] == ["none"]  # 1e-8 x the median: below float32 eps
    assert [line.split()[0] for line in weak_gradients(rms, WEAK)] == ["weak", "none"]  # 5e-6 x: weak, alive
