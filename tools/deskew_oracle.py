"""How much of a skewed drive's error is deskewing's lag: the deployed runtime with each scan deskewed by the
true motion over its own sweep (the step after its stamp, which no causal odometry knows yet), by the true step
before it (what deployment approximates: the mean of its last steps), and as deployed.

    python tools/deskew_oracle.py accuracy-data/eval-seed909-skewed-150 MODEL_DIR
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from snowlo.runtime.metrics import evaluate_trajectory
from snowlo.runtime.options import DeploymentOptions
from snowlo.runtime.poses import truth_at_instants
from snowlo.runtime.sources import open_sequence

DESKEWED_BY = {
    "the true motion over its own sweep": 0,  # scan i is swept from pose i towards pose i + 1
    "the true step before it": -1,
    "as deployed (the mean of the last estimated steps)": None,
}


def run(model_dir: Path, seq_dir: Path, offset: int | None) -> tuple[float, float, float]:
    seq = open_sequence(seq_dir)
    gt = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses
    odometry = DeploymentOptions().odometry(model_dir, seq.frame_rate_hz, None)
    frame = 0
    if offset is not None:  # the one change: the motion each scan is deskewed by

        def true_motion():
            i = int(np.clip(frame + offset, 0, len(gt) - 2))
            return np.linalg.inv(gt[i]) @ gt[i + 1]

        odometry.deskew_motion = true_motion
    stamps = seq.stamps(np.arange(len(seq)))
    poses, offsets = [], []
    for frame in range(len(seq)):
        poses.append(odometry.register(seq.read(frame), float(stamps[frame])))
        offsets.append(odometry.pose_offset_s)
    m = evaluate_trajectory(truth_at_instants(gt, stamps, np.arange(len(seq)), np.array(offsets)), np.stack(poses))  # each pose at its instant
    return m.t_rel_percent, m.r_rel_deg_per_100m, m.ate_m


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sequence", type=Path, help="a skewed simulated drive (snowlo simulate --skew)")
    parser.add_argument("model", type=Path, help="an exported model directory")
    args = parser.parse_args()
    print("| each scan deskewed by | t_rel (%) | r_rel (deg/100 m) | ATE (m) |\n|---|---:|---:|---:|")
    for label, offset in DESKEWED_BY.items():
        t_rel, r_rel, ate = run(args.model, args.sequence, offset)
        print(f"| {label} | {t_rel:.2f} | {r_rel:.2f} | {ate:.2f} |", flush=True)


if __name__ == "__main__":
    main()
