"""Pose files: KITTI (12 numbers per line, 3x4 row-major) and TUM (t tx ty tz qx qy qz qw); step composition."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


class PoseFileError(ValueError):
    pass


def compose_steps(steps) -> np.ndarray:
    """(N + 1, 4, 4) world poses from N frame-to-frame steps, starting at the identity."""
    poses = [np.eye(4)]
    for step in steps:
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def format_kitti(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.9e}" for v in p[:3].reshape(-1)) + "\n" for p in poses)


def format_tum(poses: np.ndarray, stamps: np.ndarray) -> str:
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    lines = []
    for t, p, q in zip(stamps, poses, quats):
        lines.append(" ".join(f"{v:.9f}" for v in (t, *p[:3, 3], *q)) + "\n")
    return "".join(lines)


def read_poses(path: str | Path) -> np.ndarray:
    """(N, 4, 4) from a KITTI (12 columns) or TUM (8 columns) file; errors name the file and line."""
    path = Path(path)
    if not path.is_file():
        raise PoseFileError(f"{path}: no such pose file")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            rows.append([float(v) for v in line.split()])
        except ValueError:
            raise PoseFileError(f"{path}:{number}: not a line of numbers") from None
    if not rows:
        raise PoseFileError(f"{path}: no poses")
    widths = {len(r) for r in rows}
    if widths == {12}:
        data = np.asarray(rows).reshape(-1, 3, 4)
        poses = np.tile(np.eye(4), (len(data), 1, 1))
        poses[:, :3] = data
        return poses
    if widths == {8}:
        data = np.asarray(rows)
        poses = np.tile(np.eye(4), (len(data), 1, 1))
        poses[:, :3, :3] = Rotation.from_quat(data[:, 4:8]).as_matrix()
        poses[:, :3, 3] = data[:, 1:4]
        return poses
    raise PoseFileError(f"{path}: lines have {sorted(widths)} numbers; expected 12 (KITTI) or 8 (TUM) on every line")


def read_tum_stamps(path: str | Path) -> np.ndarray:
    return np.loadtxt(path, ndmin=2)[:, 0]
