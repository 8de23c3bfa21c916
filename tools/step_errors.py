"""Where a drive goes wrong: each step of the deployed odometry against the ground truth.

    .venv/bin/python tools/step_errors.py MODEL_DIR SEQ_DIR [--frames N] [--costs]

One line per step: the true step's length, and how far the network's, the refined and the used step are from
it (``refine.motion_at_10m`` of the difference, m), the refinement's iterations and the guard's reason where it
replaced the step. ``--costs`` adds the refinement from zero motion and from the true step: where each ends,
its robust cost, and the share of source voxels with a neighbour (the rural-road diagnosis of docs/history.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from snowlo.runtime.motion_guard import MotionLimits
from snowlo.runtime.odometry import Odometry
from snowlo.runtime.poses import read_poses
from snowlo.runtime.refine import Refinement, motion_at_10m, refine_clouds
from snowlo.runtime.solver import transform_points
from snowlo.runtime.sources import open_sequence


def fit(source, target, pose: np.ndarray, config: Refinement) -> tuple[np.ndarray, np.ndarray]:
    """Point-to-plane residuals of the source cloud under ``pose`` and whether each has a neighbour within reach."""
    warped = transform_points(pose, source.xyz.astype(np.float64))
    distance, nearest = target.index.nearest(warped, config.max_distance_m)
    nearest = np.where(distance < config.max_distance_m, nearest, 0)  # the others are not used
    residual = np.einsum("ij,ij->i", target.normals[nearest].astype(np.float64), warped - target.xyz[nearest])
    return residual, distance < config.max_distance_m


def costs(source, target, true_step: np.ndarray, config: Refinement) -> str:
    """The refinement (refine_clouds) from zero motion and from the true step: how far each ends from the true
    step, its cost, the fraction of voxels it matches, and its mean loss on the voxels that both match."""
    k2 = config.kernel_m**2
    ends = {name: refine_clouds(source, target, start, config) for name, start in (("from zero", np.eye(4)), ("from true", true_step))}
    fits = {name: fit(source, target, end.pose, config) for name, end in ends.items()}
    both = np.logical_and.reduce([near for _, near in fits.values()])
    cells = []
    for name, (residual, near) in fits.items():
        loss = residual[both] ** 2 / (k2 + residual[both] ** 2)
        off = motion_at_10m(np.linalg.inv(true_step) @ ends[name].pose)
        cells.append(f"{name}: off {off:5.2f}, cost {ends[name].cost:.3f}, matched {near.mean():.3f}, loss on common {loss.mean():.4f}")
    return " | ".join(cells)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model_dir", type=Path)
    parser.add_argument("sequence", type=Path)
    parser.add_argument("--frames", type=int, default=None, help="only the first N scans")
    parser.add_argument("--costs", action="store_true", help="also score zero motion and the true step")
    args = parser.parse_args()
    seq = open_sequence(args.sequence)
    truth = read_poses(args.sequence / "poses.txt")
    odometry = Odometry(args.model_dir, motion_limits=MotionLimits.for_frame_rate(seq.frame_rate_hz))
    previous = None
    for i in range(min(args.frames or len(seq), len(seq))):
        frame = odometry.prepare(seq.read(i))
        odometry.register_frame(frame)
        current = frame.refinement_cloud
        if i:
            true_step = np.linalg.inv(truth[i - 1]) @ truth[i]
            rec = odometry.last
            off = lambda step: motion_at_10m(np.linalg.inv(true_step) @ step) if step is not None else float("nan")  # noqa: E731
            line = f"{i:4d} true {np.linalg.norm(true_step[:3, 3]):5.2f} m"
            line += f" | off: network {off(rec.raw):7.2f}, refined {off(rec.refined):6.2f}, used {off(rec.step):6.2f}"
            line += f" | {rec.refine_iterations:2d} iterations" + (f" | guard: {rec.replaced}" if rec.replaced else "")
            line += f" | kept by its fit: {rec.overruled}" if rec.overruled else ""
            if args.costs:
                line += " | " + costs(current, previous, true_step, odometry.refinement or Refinement())
            print(line, flush=True)
        previous = current


if __name__ == "__main__":
    main()
