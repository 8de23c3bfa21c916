"""Deskewing's reference instant and its second pass, side by side on skewed drives with ground truth: each run held
against the truth at its own poses' instants (docs/accuracy.md, "Why the middle").

    python tools/compare_deskew.py MODEL_DIR SEQ_DIR... [--stamps auto,end,middle] [--again]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from snowlo.runtime.metrics import evaluate_trajectory
from snowlo.runtime.options import DeploymentOptions
from snowlo.runtime.poses import truth_at_instants
from snowlo.runtime.sources import open_sequence


def run(model_dir: Path, seq_dir: Path, options: DeploymentOptions) -> tuple[float, float, float]:
    """(t_rel %, r_rel deg/100 m, ATE m) of one streaming run, its poses at the scans' stamps plus their offsets."""
    seq = open_sequence(seq_dir)
    odometry = options.odometry(model_dir, seq.frame_rate_hz, None)
    stamps = seq.stamps(np.arange(len(seq)))
    poses, offsets = [], []
    for frame in range(len(seq)):
        poses.append(odometry.register(seq.read(frame), float(stamps[frame])))
        offsets.append(odometry.pose_offset_s)
    truth = truth_at_instants(np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses, stamps, np.arange(len(seq)), np.array(offsets))
    m = evaluate_trajectory(truth, np.stack(poses))
    return m.t_rel_percent, m.r_rel_deg_per_100m, m.ate_m


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path, help="an exported model directory")
    parser.add_argument("sequences", type=Path, nargs="+", help="skewed simulated drives (snowlo simulate --skew)")
    parser.add_argument("--stamps", default="auto,end,middle", help="reference instants (--stamp values), comma-separated")
    parser.add_argument("--again", action="store_true", help="also each with deskew_again")
    args = parser.parse_args()
    print("| drive | reference instant | deskewed | t_rel (%) | r_rel (deg/100 m) | ATE (m) |\n|---|---|---|---:|---:|---:|")
    for seq_dir in args.sequences:
        for stamp in args.stamps.split(","):
            for again in (False, True) if args.again else (False,):
                t_rel, r_rel, ate = run(args.model, seq_dir, DeploymentOptions(stamp=stamp, deskew_again=again))
                print(f"| {seq_dir.name} | {stamp} | {'again' if again else 'once'} | {t_rel:.3f} | {r_rel:.3f} | {ate:.3f} |", flush=True)


if __name__ == "__main__":
    main()
