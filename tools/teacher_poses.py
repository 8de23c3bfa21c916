"""The deployed runtime as teacher: reference poses for real sequences without ground truth (issue: the next checkpoint).

    .venv/bin/python tools/teacher_poses.py MODEL_DIR SEQ[:PLATFORM]... [--max-cost 0.3] [--min-matched 0.8]

Runs ``snowlo run``'s deployment over each sequence (PLATFORM: car, robot or handheld; default car) and writes beside
its scans ``teacher_poses.txt`` (KITTI rows, the first scan's LiDAR frame) and ``teacher_steps.csv``: per step, the
refined step's robust cost and matched share on the local map (refine.fit_at's terms), whether the motion guard
replaced it or the scan was coasted over, and whether it is kept as a label (a good fit, nothing replaced). With
ground truth (a simulated drive, the keyframe walks' SLAM poses) the kept and dropped steps' errors against it are
printed: how good the teacher is where that can be known. Files are written atomically, replaced only with --force.
"""

from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path

import numpy as np

from snowlo.runtime.files import atomic_write_text
from snowlo.runtime.options import DeploymentOptions
from snowlo.runtime.poses import format_kitti
from snowlo.runtime.solver import rotation_angle
from snowlo.runtime.sources import open_sequence

POSES, STEPS = "teacher_poses.txt", "teacher_steps.csv"


def teach(model_dir: Path, folder: Path, platform: str, max_cost: float, min_matched: float) -> tuple[np.ndarray, list[dict]]:
    """The deployed poses of every scan and one row per step (scan i from i - 1)."""
    sequence = open_sequence(folder)
    odometry = DeploymentOptions(platform=platform).odometry(model_dir, sequence.frame_rate_hz)
    stamps = sequence.stamps(np.arange(len(sequence)))
    poses, rows = [], []
    for i in range(len(sequence)):
        poses.append(odometry.register(sequence.read(i), float(stamps[i])))
        if i == 0:
            continue
        last = odometry.last
        cost, matched = last.fit if last.fit is not None else (float("nan"), float("nan"))
        why = "coasted" if last.skipped else "guard replaced" if last.replaced else None
        if why is None and not (cost <= max_cost and matched >= min_matched):
            why = "fit"
        rows.append({"step": i, "cost": cost, "matched": matched, "kept": why is None, "dropped_for": why or ""})
    return np.stack(poses), rows


def step_errors(poses: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each step's translation (m) and rotation (deg) error against the truth's step."""
    t, r = [], []
    for i in range(1, len(poses)):
        error = np.linalg.inv(np.linalg.inv(truth[i - 1]) @ truth[i]) @ (np.linalg.inv(poses[i - 1]) @ poses[i])
        t.append(np.linalg.norm(error[:3, 3]))
        r.append(np.degrees(rotation_angle(error[:3, :3])))
    return np.array(t), np.array(r)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model_dir", type=Path)
    parser.add_argument("sequences", nargs="+", help="SEQ or SEQ:PLATFORM")
    parser.add_argument("--max-cost", type=float, default=0.3, help="a kept step's robust cost on the map at most this (0..1)")
    parser.add_argument("--min-matched", type=float, default=0.8, help="and at least this share of its voxels matched")
    parser.add_argument("--force", action="store_true", help="replace existing teacher files")
    args = parser.parse_args()
    for item in args.sequences:
        name, _, platform = item.partition(":")
        folder = Path(name)
        if not args.force and any((folder / f).exists() for f in (POSES, STEPS)):
            raise SystemExit(f"{folder}: {POSES} or {STEPS} exists (--force replaces them)")
        poses, rows = teach(args.model_dir, folder, platform or "car", args.max_cost, args.min_matched)
        table = io.StringIO()
        writer = csv.DictWriter(table, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_text(folder / STEPS, table.getvalue(), overwrite=args.force)
        atomic_write_text(folder / POSES, format_kitti(poses), overwrite=args.force)
        kept = np.array([r["kept"] for r in rows])
        line = f"{folder.name}: {kept.sum()} of {len(kept)} steps kept"
        truth = open_sequence(folder).gt_poses
        if truth is not None:
            t, r = step_errors(poses, np.linalg.inv(truth[0]) @ truth)
            for label, chosen in (("kept", kept), ("dropped", ~kept)):
                if chosen.any():
                    line += f"; {label}: step error median {np.median(t[chosen]) * 100:.1f} cm / {np.median(r[chosen]):.2f} deg, "
                    line += f"95th pct {np.percentile(t[chosen], 95) * 100:.1f} cm / {np.percentile(r[chosen], 95):.2f} deg"
        print(line, flush=True)


if __name__ == "__main__":
    main()
