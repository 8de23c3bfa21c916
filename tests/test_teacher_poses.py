"""tools/teacher_poses.py: the deployed runtime's poses and per-step fit written beside a sequence, its errors told."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from snowlo.runtime.options import DeploymentOptions
from snowlo.runtime.poses import read_poses
from snowlo.runtime.sources import open_sequence
from snowlo.sim.simulator import SimConfig, write_sequence

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "teacher_poses.py"


@pytest.mark.slow  # a run of the script and the same deployment streamed beside it: ~1-2 min
def test_the_teacher_writes_the_deployed_poses_and_keeps_the_steps_that_fit(tmp_path, exported_small):
    _, model_dir = exported_small
    drive = write_sequence(tmp_path / "drive", SimConfig(frames=6, snow="none", seed=47))
    command = [sys.executable, str(SCRIPT), str(model_dir), str(drive)]
    out = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "of 5 steps kept" in out.stdout and "step error median" in out.stdout  # the simulator's truth is there
    poses = read_poses(drive / "teacher_poses.txt")
    odometry = DeploymentOptions().odometry(model_dir, 10.0)  # the same deployment, streamed here
    sequence = open_sequence(drive)
    expected = np.stack([odometry.register(sequence.read(i), float(t)) for i, t in enumerate(sequence.stamps(np.arange(6)))])
    np.testing.assert_allclose(poses, expected, atol=1e-6)
    rows = list(csv.DictReader((drive / "teacher_steps.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5]
    for r in rows:  # kept exactly where nothing replaced the step and its fit passes both thresholds
        fits = float(r["cost"]) <= 0.3 and float(r["matched"]) >= 0.8
        assert (r["kept"] == "True") == (r["dropped_for"] == "") and (r["dropped_for"] != "fit" or not fits)
    again = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert again.returncode != 0 and "--force" in again.stderr  # an earlier result is not replaced silently
