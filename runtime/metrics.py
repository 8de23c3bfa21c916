"""Odometry metrics: the KITTI devkit's relative errors and the absolute trajectory error (ATE)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KITTI_LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)  # m, the devkit's segment lengths
KITTI_STEP = 10  # a segment starts every 10 frames


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length (m) at every frame."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def segment_errors(gt: np.ndarray, est: np.ndarray, lengths=KITTI_LENGTHS, step: int = KITTI_STEP) -> list[tuple[int, float, float, float]]:
    """(first frame, length, t_err / L, r_err / L [rad/m]) of every devkit segment (docs/design.md, "Formulas")."""
    gt, est = _check(gt, est)
    dist = trajectory_distances(gt)
    out = []
    for first in range(0, len(gt), step):
        for length in lengths:
            beyond = np.nonzero(dist > dist[first] + length)[0]
            if len(beyond) == 0:
                continue
            last = int(beyond[0])
            delta_gt = np.linalg.inv(gt[first]) @ gt[last]
            delta_est = np.linalg.inv(est[first]) @ est[last]
            err = np.linalg.inv(delta_est) @ delta_gt
            t_err = np.linalg.norm(err[:3, 3])
            r_err = np.arccos(np.clip((np.trace(err[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
            out.append((first, float(length), t_err / length, r_err / length))
    return out


def kitti_errors(gt_poses: np.ndarray, est_poses: np.ndarray, lengths=KITTI_LENGTHS) -> tuple[float, float]:
    """(t_rel in %, r_rel in deg/100 m) averaged over all segments; NaN when the path is shorter
    than the shortest segment length (pass shorter ``lengths`` for short sequences)."""
    segs = segment_errors(gt_poses, est_poses, lengths)
    if not segs:
        return float("nan"), float("nan")
    t = np.mean([s[2] for s in segs]) * 100.0
    r = np.mean([s[3] for s in segs]) * 180.0 / np.pi * 100.0
    return float(t), float(r)


def fitting_lengths(gt_poses: np.ndarray) -> tuple[float, ...]:
    """The KITTI lengths when the path reaches 100 m; otherwise 8 lengths from 10 % to 80 % of the
    path (short simulated sequences), so that t_rel / r_rel are still defined. Say which in reports."""
    total = trajectory_distances(np.asarray(gt_poses))[-1]
    if total > KITTI_LENGTHS[0]:
        return KITTI_LENGTHS
    return tuple(float(total) * f for f in np.linspace(0.1, 0.8, 8))


def umeyama_se3(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rigid (no scale) least-squares alignment T with T @ source ~ target (Umeyama 1991)."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    cov = (target - mu_t).T @ (source - mu_s) / len(source)
    u, _, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    sign[2, 2] = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0
    rot = u @ sign @ vt
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = mu_t - rot @ mu_s
    return t


def absolute_trajectory_error(gt_poses: np.ndarray, est_poses: np.ndarray) -> float:
    """RMSE (m) of positions after SE(3) Umeyama alignment of the estimate onto the ground truth; NaN for fewer than
    two poses, which any alignment fits exactly (not an error of 0)."""
    gt, est = _check(gt_poses, est_poses)
    if len(gt) < 2:
        return float("nan")
    align = umeyama_se3(est[:, :3, 3], gt[:, :3, 3])
    moved = est[:, :3, 3] @ align[:3, :3].T + align[:3, 3]
    return float(np.sqrt(np.mean(np.sum((moved - gt[:, :3, 3]) ** 2, axis=1))))


@dataclass(frozen=True)
class TrajectoryMetrics:
    t_rel_percent: float
    r_rel_deg_per_100m: float
    ate_m: float
    segment_lengths: tuple[float, ...]  # the KITTI lengths, or fitting_lengths' shorter ones

    @property
    def segments(self) -> str:
        return segments_label(self.segment_lengths)

    def to_dict(self) -> dict:
        return {"t_rel_percent": self.t_rel_percent, "r_rel_deg_per_100m": self.r_rel_deg_per_100m, "ate_m": self.ate_m, "segments": self.segments}


def segments_label(lengths) -> str:
    """How reports name the segment lengths that ``fitting_lengths`` chose."""
    return "KITTI 100..800 m" if tuple(lengths) == KITTI_LENGTHS else f"{lengths[0]:.0f}..{lengths[-1]:.0f} m (path under 100 m)"


def evaluate_trajectory(gt_poses: np.ndarray, est_poses: np.ndarray) -> TrajectoryMetrics:
    """The one trajectory evaluation of every command: both trajectories start at the identity; KITTI
    t_rel / r_rel over ``fitting_lengths`` (the devkit's segments, or shorter ones on paths under
    100 m, so that the same poses give the same numbers everywhere); ATE after SE(3) alignment."""
    gt, est = _check(gt_poses, est_poses)
    gt, est = np.linalg.inv(gt[0]) @ gt, np.linalg.inv(est[0]) @ est
    lengths = fitting_lengths(gt)
    t_rel, r_rel = kitti_errors(gt, est, lengths)
    return TrajectoryMetrics(t_rel, r_rel, absolute_trajectory_error(gt, est), tuple(float(x) for x in lengths))


def _check(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt, est = np.asarray(gt, dtype=np.float64), np.asarray(est, dtype=np.float64)
    if gt.shape != est.shape or gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"pose arrays must both be (N, 4, 4); got {gt.shape} and {est.shape}")
    return gt, est
