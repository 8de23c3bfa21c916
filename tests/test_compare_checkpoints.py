"""scripts/compare_checkpoints.py: each checkpoint exported once, run deployed and alone on every sequence."""

from __future__ import annotations

import re
import statistics
import subprocess
import sys
from pathlib import Path

from snowlo.sim.simulator import SimConfig, write_sequence

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "compare_checkpoints.py"


def test_each_checkpoint_is_exported_once_and_scored_on_every_sequence(tmp_path, exported_small):
    checkpoint, _ = exported_small
    drives = [write_sequence(tmp_path / f"drive{seed}", SimConfig(frames=8, snow="none", seed=seed)) for seed in (44, 45)]
    command = [sys.executable, str(SCRIPT), str(checkpoint), *(f"--seq={d}" for d in drives), f"--exports={tmp_path / 'exports'}"]
    first = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr
    manifest = tmp_path / "exports" / f"{checkpoint.parent.name}-{checkpoint.stem}" / "manifest.json"
    stamp = manifest.stat().st_mtime_ns
    rows = [line for line in first.stdout.splitlines() if "snowlo (runtime)" in line]
    assert [line.split()[1] for line in rows] == ["drive44", "drive45"]
    deployed = [float(re.search(r"snowlo \(runtime\) +([\d.]+) /", line).group(1)) for line in rows]
    assert all(re.search(r"guard \d+ \| network only +[\d.]+ / +[\d.]+$", line) for line in rows)
    mean = float(re.search(r"mean deployed t_rel ([\d.]+) %", first.stdout).group(1))
    assert abs(mean - statistics.fmean(deployed)) < 0.006  # the rule's figure is the mean of the rows printed
    again = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0 and again.stdout == first.stdout  # the same figures from the graphs already there
    assert manifest.stat().st_mtime_ns == stamp  # not exported a second time
