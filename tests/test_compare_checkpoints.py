"""tools/compare_checkpoints.py: each checkpoint exported once, run deployed and alone on every sequence."""

from __future__ import annotations

import importlib.util
import json
import re
import statistics
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from snowlo.model import load_checkpoint, save_checkpoint
from snowlo.runtime.manifest import sha256_file
from snowlo.sim.simulator import SimConfig, write_sequence

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "compare_checkpoints.py"


@pytest.mark.slow
def test_each_checkpoint_is_exported_once_and_scored_on_every_sequence(tmp_path, exported_small):
    checkpoint, _ = exported_small
    exports = tmp_path / "exports"
    drives = [write_sequence(tmp_path / f"drive{seed}", SimConfig(frames=6, snow="none", seed=seed)) for seed in (44, 45)]
    command = [sys.executable, str(SCRIPT), str(checkpoint), *(f"--seq={d}" for d in drives), f"--exports={exports}"]
    out = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr
    rows = [line for line in out.stdout.splitlines() if "snowlo (runtime)" in line]
    assert [line.split()[1] for line in rows] == ["drive44", "drive45"]
    cell = r"+[\d.]+ / +[\d.]+ / ATE [\d.]+"
    assert all(re.search(rf"guard \d+ \| network only {cell} \| network only, from the prior {cell}$", line) for line in rows)
    deployed = [float(re.search(r"snowlo \(runtime\) +([\d.]+) /", line).group(1)) for line in rows]
    mean = float(re.search(r"mean deployed t_rel ([\d.]+) %", out.stdout).group(1))
    assert abs(mean - statistics.fmean(deployed)) < 0.006  # the rule's figure is the mean of the rows printed

    spec = importlib.util.spec_from_file_location("compare_checkpoints", SCRIPT)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    manifest = exports / f"{checkpoint.parent.name}-{checkpoint.stem}" / "manifest.json"
    stamp = manifest.stat().st_mtime_ns
    assert script.exported(checkpoint, exports) == manifest.parent and manifest.stat().st_mtime_ns == stamp  # reused
    changed = tmp_path / checkpoint.parent.name / checkpoint.name  # the same name, other weights: a run's last.pt a step on
    changed.parent.mkdir()
    model = load_checkpoint(checkpoint)
    with torch.no_grad():
        model.flow_heads[0].to_flow.weight.mul_(0.5)
    save_checkpoint(model, changed)
    assert script.exported(changed, exports) == manifest.parent
    assert json.loads(manifest.read_text())["checkpoint"]["sha256"] == sha256_file(changed)  # exported again, not reused

    # the gates: the first checkpoint is today's, the changed one the candidate; the exit code is their verdict
    gate_command = [*command[:2], str(checkpoint), str(changed), *command[3:], "--gate", f"--json={tmp_path / 'gate.json'}"]
    gated = subprocess.run(gate_command, capture_output=True, text=True, timeout=900)
    verdicts = [line for line in gated.stdout.splitlines() if line.startswith(f"gate {changed}: ")]
    # the fixture's attention weight decayed to a denormal (conftest), and so its partner's gradient is zero
    assert len(verdicts) == 3 and "every weight alive: FAIL (encoder.ppwp.mpwp.w_q2.weight (max |w| 2.8e-37)" in verdicts[0], gated.stdout + gated.stderr
    assert "mpwp.w_k2.weight (0.0e+00 vs median" in verdicts[0] and gated.returncode == 1
    figures = json.loads((tmp_path / "gate.json").read_text())
    alone = {c: [figures[str(c)][d]["network only, from the prior"]["t_rel"] for d in ("drive44", "drive45")] for c in (checkpoint, changed)}
    assert verdicts[1].endswith("pass") == all(new < old for new, old in zip(alone[changed], alone[checkpoint]))
    identity = {c: [figures[str(c)][d]["network only"]["t_rel"] for d in ("drive44", "drive45")] for c in (checkpoint, changed)}
    beside = next(line for line in gated.stdout.splitlines() if line.startswith(f"not a gate, {changed}: "))
    assert beside.endswith("yes") == all(new < old for new, old in zip(identity[changed], identity[checkpoint]))
    # six scans are a path under 100 m: deployed "no worse" is held in ATE, within half the last digit snowlo run prints
    assert all(figures[str(c)][d]["short_path"] for c in (checkpoint, changed) for d in ("drive44", "drive45"))
    ate = {c: [figures[str(c)][d]["snowlo (runtime)"]["ate"] for d in ("drive44", "drive45")] for c in (checkpoint, changed)}
    assert verdicts[2].endswith("pass") == all(new <= old + 0.0005 for new, old in zip(ate[changed], ate[checkpoint]))
