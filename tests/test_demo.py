"""The quick start's first command, ``snowlo demo``, and the checkpoint it uses."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from snowlo.data import bundled_checkpoint
from snowlo.model import ModelConfig, load_checkpoint, read_checkpoint
from snowlo.model.health import dead_weights, gradient_rms, weak_gradients
from snowlo.sim.simulator import SimConfig, write_sequence

from .conftest import run_cli as run

WADS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "wads-10"  # real scans beside the checkout


def test_bundled_checkpoint_is_the_recipes_architecture_and_every_weight_matrix_is_alive():
    ckpt = bundled_checkpoint()
    if ckpt is None:
        pytest.skip("this checkout ships no trained checkpoint")
    assert ckpt.stat().st_size <= 20 * 2**20
    payload = read_checkpoint(ckpt)
    # the default architecture with the two choices that make a deployed frame cheaper trained in (configs/recipe*.toml)
    assert ModelConfig.from_saved(payload["config"]) == ModelConfig(nonlocal_variant="superpoint", normal_source="voxels")
    assert "training" not in payload["meta"]  # shipped without optimiser state
    assert {"recipe", "selected_by", "epochs", "history"} <= set(payload["meta"])
    assert not dead_weights(load_checkpoint(ckpt))  # every weight matrix has max |w| > 1e-4 (the first one's MPWP: 2.8e-37)


@pytest.mark.slow
def test_every_parameter_of_the_bundled_checkpoint_gets_a_gradient_on_a_real_layout_pair(tmp_path):
    ckpt = bundled_checkpoint()
    if ckpt is None:
        pytest.skip("this checkout ships no trained checkpoint")
    drive = write_sequence(tmp_path / "drive", SimConfig(frames=3, snow="heavy", seed=41))  # hdl64: 8192 points at l0
    rms = gradient_rms(load_checkpoint(ckpt), drive)
    assert not weak_gradients(rms), weak_gradients(rms)
    assert rms["encoder.ppwp.mpwp.w_q2.weight"] > 0 and rms["encoder.ppwp.mpwp.w_o.weight"] > 0  # MPWP's attention learns


@pytest.mark.slow
def test_demo_prints_the_table_and_writes_the_plot(tmp_path):
    out = tmp_path / "demo"
    result = run("demo", "--out", str(out), "--frames", "6", "--threads", "2")
    assert result.returncode == 0, result.stdout + result.stderr
    for method in ("snowlo (runtime)", "snowlo, no refinement", "snowlo, mask off", "network only", "ICP-po2pl (Open3D)", "constant velocity"):
        assert method in result.stdout
    assert (out / "trajectory.png").stat().st_size > 10000
    assert (out / "model" / "manifest.json").is_file() and (out / "sequence" / "poses.txt").is_file()
    again = run("demo", "--out", str(out), "--frames", "6")
    assert again.returncode == 2 and "already exists" in again.stderr
    # the bundled checkpoint's export holds parity on real snowy scans (WADS, HDL-64 layout)
    if WADS.is_dir() and bundled_checkpoint() is not None:
        parity = run("parity", str(bundled_checkpoint()), str(out / "model"), "--data", str(WADS), "--frames", "3")
        assert parity.returncode == 0 and "PARITY OK" in parity.stdout, parity.stdout
        # ... and runs on them (ten scans, no timestamps: 10 Hz assumed, and said)
        ran = run("run", str(out / "model"), str(WADS), "--out", str(tmp_path / "runs"), "--json")
        assert ran.returncode == 0 and json.loads(ran.stdout)["frames"] == 10 and "no timestamps" in ran.stderr, ran.stderr


@pytest.mark.skipif(not WADS.is_dir(), reason="the WADS scans are not beside this checkout")
def test_snow_filters_and_snow_statistics_on_real_snow():
    scored = run("snow", str(WADS), "--frames", "2", "--json")
    assert scored.returncode == 0, scored.stderr
    scores = json.loads(scored.stdout)
    assert scores["mask 0.01 (paper)"]["recall"] > 0.9  # the paper's mask removes nearly all real falling snow
    stats = run("snow", str(WADS), "--stats", "--json")
    assert stats.returncode == 0, stats.stderr
    figures = json.loads(stats.stdout)
    assert figures["scans"] == 10 and 0.04 < figures["falling_share"] < 0.07 and 3.0 < figures["falling_range_m"][1] < 10.0
