"""tools/step_errors.py on a simulated drive: one line per step, each measured against the true step."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from snowlo.sim.simulator import SimConfig, write_sequence

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "step_errors.py"


def test_step_errors_prints_each_step_against_the_truth(tmp_path, exported_small):
    _, model_dir = exported_small
    drive = write_sequence(tmp_path / "drive", SimConfig(frames=4, snow="none", seed=43))
    out = subprocess.run([sys.executable, str(SCRIPT), str(model_dir), str(drive), "--costs"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert [int(line.split()[0]) for line in lines] == [1, 2, 3]
    for line in lines:
        true_length = float(re.search(r"true +([\d.]+) m", line).group(1))
        assert 0.3 < true_length < 3.0  # the simulator's city drive moves 0.5-2 m per scan
        # started at the true step, the refinement stays near it on the street grid: the script composed
        # the true step the right way round (inverted or from the wrong pair, it would start a step away)
        from_true = float(re.search(r"from true: off +([\d.]+)", line).group(1))
        assert from_true < 0.2, line
        # and the refinement from zero motion is scored alike
        assert re.search(r"from zero: off +[\d.]+, cost [\d.]+, matched [\d.]+, loss on common [\d.]+", line)
