"""Pose files: KITTI (12 numbers per line, 3x4 row-major) and TUM (t tx ty tz qx qy qz qw); step composition."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.linalg import expm, logm
from scipy.spatial.transform import Rotation

from .errors import SnowloError


class PoseFileError(SnowloError, ValueError):
    pass


def compose_steps(steps) -> np.ndarray:
    """(N + 1, 4, 4) world poses from N frame-to-frame steps, starting at the identity."""
    poses = [np.eye(4)]
    for step in steps:
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def step_power(step: np.ndarray, exponent: float) -> np.ndarray:
    """``step`` (4, 4) to a real power on SE(3): the same screw motion, ``exponent`` times as far (1/2: the first half of
    a step spanning two intervals at constant velocity)."""
    if exponent == 1:
        return np.array(step, dtype=np.float64)
    twist = logm(np.asarray(step, dtype=np.float64)).real  # a rotation below 180 deg: the principal logarithm is real
    out = expm(exponent * twist)
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def poses_at(poses: np.ndarray, stamps: np.ndarray, instants: np.ndarray) -> np.ndarray:
    """(M, 4, 4) the trajectory ``poses`` (N, 4, 4) at ``stamps`` (N, increasing) evaluated at ``instants`` (M): the
    position linear and the rotation slerped between the two poses around each instant, as the simulator moves the
    sensor through a sweep; beyond the first or the last stamp the nearest step goes on. How a run whose poses are
    for other instants than the scans' stamps (deskewing's reference instant) is held against the ground truth."""
    poses, stamps, instants = np.asarray(poses, dtype=np.float64), np.asarray(stamps, dtype=np.float64), np.asarray(instants, dtype=np.float64)
    if len(poses) < 2 or len(stamps) != len(poses) or np.any(np.diff(stamps) <= 0):
        raise ValueError(f"poses_at: needs >= 2 poses at increasing stamps, got {len(poses)} poses and {len(stamps)} stamps")
    i = np.clip(np.searchsorted(stamps, instants, side="right") - 1, 0, len(stamps) - 2)
    fraction = (instants - stamps[i]) / (stamps[i + 1] - stamps[i])
    start, end = poses[i], poses[i + 1]
    relative = Rotation.from_matrix(np.transpose(start[:, :3, :3], (0, 2, 1)) @ end[:, :3, :3]).as_rotvec()
    out = np.tile(np.eye(4), (len(instants), 1, 1))
    out[:, :3, :3] = start[:, :3, :3] @ Rotation.from_rotvec(fraction[:, None] * relative).as_matrix()
    out[:, :3, 3] = start[:, :3, 3] + fraction[:, None] * (end[:, :3, 3] - start[:, :3, 3])
    return out


def truth_at_instants(gt_poses: np.ndarray, stamps: np.ndarray, frames: np.ndarray, offsets_s: np.ndarray) -> np.ndarray:
    """The ground truth of ``frames`` at each one's pose instant: its stamp plus its offset (deskewing's reference
    instant; ``poses_at``), where any offset is non-zero and the stamps increase; else the ground-truth poses as they are."""
    frames, offsets_s = np.asarray(frames), np.asarray(offsets_s, dtype=np.float64)
    if not np.any(offsets_s) or len(gt_poses) < 2 or np.any(np.diff(stamps) <= 0):
        return np.asarray(gt_poses)[frames]
    return poses_at(gt_poses, stamps, np.asarray(stamps)[frames] + offsets_s)


def format_kitti(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.9e}" for v in p[:3].reshape(-1)) + "\n" for p in poses)


def format_tum(poses: np.ndarray, stamps: np.ndarray) -> str:
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    lines = []
    for t, p, q in zip(stamps, poses, quats):
        lines.append(" ".join(f"{v:.9f}" for v in (t, *p[:3, 3], *q)) + "\n")
    return "".join(lines)


# KITTI poses are written with 6-9 significant digits; a rotation further from orthonormal than this is
# not a rounding of one (a scaled, sheared or singular matrix)
ROTATION_TOL = 1e-4
QUAT_NORM_TOL = 1e-3


def read_poses(path: str | Path) -> np.ndarray:
    """(N, 4, 4) from a KITTI (12 columns) or TUM (8 columns) file; errors name the file and line."""
    path = Path(path)
    if not path.is_file():
        raise PoseFileError(f"{path}: no such pose file")
    rows, numbers = [], []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            rows.append([float(v) for v in line.split()])
        except ValueError:
            raise PoseFileError(f"{path}:{number}: not a line of numbers") from None
        numbers.append(number)
    if not rows:
        raise PoseFileError(f"{path}: no poses")
    widths = {len(r) for r in rows}
    if widths not in ({12}, {8}):
        raise PoseFileError(f"{path}: lines have {sorted(widths)} numbers; expected 12 (KITTI) or 8 (TUM) on every line")
    data = np.asarray(rows)
    for number, row in zip(numbers, data):
        if not np.isfinite(row).all():
            raise PoseFileError(f"{path}:{number}: NaN or inf in the pose")
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    if widths == {12}:
        poses[:, :3] = data.reshape(-1, 3, 4)
    else:
        quats = data[:, 4:8]
        norms = np.linalg.norm(quats, axis=1)
        for number, norm in zip(numbers, norms):
            if abs(norm - 1.0) > QUAT_NORM_TOL:
                raise PoseFileError(f"{path}:{number}: quaternion norm {norm:.6g} is not 1 (not a rotation)")
        poses[:, :3, :3] = Rotation.from_quat(quats).as_matrix()
        poses[:, :3, 3] = data[:, 1:4]
        for number, before, stamp in zip(numbers[1:], data[:-1, 0], data[1:, 0]):
            if not stamp > before:  # a pose per instant, in time order, as every TUM reader expects
                raise PoseFileError(f"{path}:{number}: stamp {stamp:.9f} does not come after the line before's {before:.9f}; TUM stamps must increase")
    for number, rotation in zip(numbers, poses[:, :3, :3]):
        problem = rotation_problem(rotation)
        if problem:
            raise PoseFileError(f"{path}:{number}: not a rigid pose ({problem})")
    return poses


def rotation_problem(rotation: np.ndarray) -> str | None:
    """Why a 3 x 3 matrix is not a rotation as pose files write one (non-finite, a reflection, scaled, sheared
    or singular), or None."""
    if not np.isfinite(rotation).all():
        return "NaN or inf in the rotation"
    error = np.abs(rotation.T @ rotation - np.eye(3)).max()
    if np.linalg.det(rotation) < 0:
        return "a reflection"
    if error > ROTATION_TOL:
        return f"R^T R differs from I by {error:.3g}; scaled, sheared or singular rotation"
    return None


def read_tum_stamps(path: str | Path) -> np.ndarray:
    return np.loadtxt(path, ndmin=2)[:, 0]
