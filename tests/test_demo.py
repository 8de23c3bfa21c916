"""The quick start's first command, ``snowlo demo``, and the checkpoint it uses."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from snowlo.data import bundled_checkpoint
from snowlo.model import ModelConfig, read_checkpoint

from .conftest import run_cli as run

WADS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "wads-10"  # real scans beside the checkout


def test_bundled_checkpoint_is_the_default_architecture_with_the_superpoint_non_local_block():
    ckpt = bundled_checkpoint()
    if ckpt is None:
        pytest.skip("this checkout ships no trained checkpoint")
    assert ckpt.stat().st_size <= 20 * 2**20
    payload = read_checkpoint(ckpt)
    # the default architecture as it was trained (before attention_prenorm, the MPWP fix, existed),
    # switched to the superpoint non-local block with the same weights (scripts/superpoint_checkpoint.py)
    assert ModelConfig.from_saved(payload["config"]) == ModelConfig(attention_prenorm=False, nonlocal_variant="superpoint")
    assert "training" not in payload["meta"]  # shipped without optimiser state
    assert {"recipe", "epochs", "nonlocal_variant_switched"} <= set(payload["meta"])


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
