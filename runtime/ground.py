"""The ground plane: fitted per scan (for the paper's ground removal, IV-A), and used to align z, roll
and pitch of each frame-to-frame step (paper silent; docs/paper-silent.md).

With the ground removed, the network sees mostly vertical surfaces (facades, poles, trunks), whose
horizontal normals pin x, y and yaw well but z, roll and pitch only weakly. The two scans' ground
planes fix exactly those three: a step T = (R, t) mapping source into target must carry the source
plane (n_s, d_s) onto the target plane (n_t, d_t), i.e. R n_s = n_t and n_t . t = d_s - d_t.
``align_to_ground`` makes the smallest change to T that satisfies both, keeping x, y and yaw (the
split of LeGO-LOAM's two-step optimisation: ground for [t_z, roll, pitch], the rest for [t_x, t_y, yaw]).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .solver import rotation_angle
from .voxels import voxel_downsample


@dataclass(frozen=True)
class GroundFit:
    # RANSAC on a coarse copy of the cloud; the plane's normal within max_tilt_deg of +z, below the sensor
    voxel: float = 1.0
    threshold: float = 0.2
    iterations: int = 60
    max_tilt_deg: float = 20.0
    # then, on the raw points within candidate_band of that plane, a second RANSAC with a band tighter
    # than a kerb (0.15 m), so that it takes the road and not a road-and-sidewalk compromise, and least
    # squares on its inliers: the coarse plane is good to ~0.5 deg, the refined one to ~0.01 deg
    candidate_band: float = 0.3
    fine_threshold: float = 0.05
    fine_iterations: int = 100
    fine_max_points: int = 5000  # RANSAC on a random subset of the candidates
    refine_max_points: int = 30000  # the candidates come from every k-th raw point (precision to spare)
    refine_steps: int = 2  # least-squares passes (0: the coarse RANSAC plane)
    min_inliers: int = 50
    seed: int = 0


def fit_ground(points: np.ndarray, cfg: GroundFit = GroundFit()) -> np.ndarray | None:
    """(4,) plane a, b, c, d (unit normal up, a x + b y + c z + d = 0, d > 0: the sensor is above it),
    or None when no near-horizontal plane below the sensor is found."""
    if len(points) < 3:
        return None
    points = np.ascontiguousarray(points, dtype=np.float64)
    coarse = voxel_downsample(points, cfg.voxel)[0]
    low = coarse[coarse[:, 2] < np.percentile(coarse[:, 2], 40)] if len(coarse) > 10 else coarse  # facades cannot win
    if len(low) < 3:
        return None
    rng = np.random.default_rng(cfg.seed)
    plane, support = ransac_plane(low, cfg.threshold, cfg.iterations, rng)
    if plane is None or not _is_ground(plane, cfg) or support < 3:
        return None
    if cfg.refine_steps == 0:
        return plane
    strided = points[:: max(1, len(points) // cfg.refine_max_points)]
    candidates = strided[np.abs(strided @ plane[:3] + plane[3]) < cfg.candidate_band]
    if len(candidates) < cfg.min_inliers:
        return plane
    sample = candidates[rng.integers(0, len(candidates), min(len(candidates), cfg.fine_max_points))]
    fine, _ = ransac_plane(sample, cfg.fine_threshold, cfg.fine_iterations, rng)
    if fine is None or not _is_ground(fine, cfg):
        return plane
    for _ in range(cfg.refine_steps):
        near = candidates[np.abs(candidates @ fine[:3] + fine[3]) < cfg.fine_threshold]
        if len(near) < cfg.min_inliers:
            break
        centre = near.mean(axis=0)
        spread = near - centre
        normal = np.linalg.eigh(spread.T @ spread)[1][:, 0]  # least-squares plane: smallest eigenvector
        refined = _upwards(np.r_[normal, -normal @ centre])
        if not _is_ground(refined, cfg):
            break
        fine = refined
    return fine


def ransac_plane(points: np.ndarray, threshold: float, iterations: int, rng: np.random.Generator) -> tuple[np.ndarray | None, int]:
    """(the plane, upward, through the 3 sampled points with most points within threshold; its count).

    Written here rather than Open3D's ``segment_plane``: that one runs its iterations in parallel and,
    seeded or not, returns slightly different planes from run to run (isl-org/Open3D#7270), and a
    1e-6 change of the ground plane moves points across the ground band, so the same scans gave
    different trajectories. All iterations are scored at once: a few ms per scan.
    """
    triples = points[rng.integers(0, len(points), (iterations, 3))]  # (k, 3 points, xyz)
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    valid = lengths > 1e-9  # collinear or repeated samples span no plane
    if not valid.any():
        return None, 0
    normals = normals[valid] / lengths[valid, None]
    offsets = -np.einsum("kj,kj->k", normals, triples[valid, 0])
    distances = points.astype(np.float32) @ normals.T.astype(np.float32) + offsets.astype(np.float32)  # float32: only counted
    support = (np.abs(distances) < threshold).sum(axis=0)
    best = int(np.argmax(support))  # the first of equals: deterministic
    return _upwards(np.r_[normals[best], offsets[best]]), int(support[best])


def _upwards(plane: np.ndarray) -> np.ndarray:
    plane = plane / np.linalg.norm(plane[:3])
    return -plane if plane[2] < 0 else plane


def _is_ground(plane: np.ndarray, cfg: GroundFit) -> bool:
    return np.degrees(np.arccos(min(1.0, plane[2]))) <= cfg.max_tilt_deg and plane[3] > 0


@dataclass(frozen=True)
class GroundAlignment:
    # a larger correction means the two planes are not the same ground (a ramp, a kerb fitted):
    # the step is left as the network gave it
    max_rotation_deg: float = 3.0
    max_translation_m: float = 0.5

    @classmethod
    def after_refinement(cls) -> GroundAlignment:
        """For a step the refinement (refine.py) already solved on the ground itself: the planes only remove
        what is left on flat ground. On rolling terrain two scans' planes are different patches of ground,
        degrees apart, and a wide gate let them tilt good steps, so the gate is tight (docs/paper-silent.md)."""
        return cls(max_rotation_deg=0.1, max_translation_m=0.05)

    @classmethod
    def for_refinement(cls, refining: bool) -> GroundAlignment:
        """The gate for a step that the refinement solved (``refining``) or that is the network's own."""
        return cls.after_refinement() if refining else cls()


def align_to_ground(
    step: np.ndarray, source_plane: np.ndarray | None, target_plane: np.ndarray | None, limits: GroundAlignment = GroundAlignment()
) -> tuple[np.ndarray, bool]:
    """(the step with z, roll and pitch taken from the ground planes, whether it was changed)."""
    if source_plane is None or target_plane is None:
        return step, False
    n_s, d_s, n_t, d_t = source_plane[:3], source_plane[3], target_plane[:3], target_plane[3]
    correction = rotation_between(step[:3, :3] @ n_s, n_t)  # about a horizontal axis: yaw is kept
    t = correction @ step[:3, 3]
    shift = d_s - d_t - n_t @ t  # along the target's normal only: x and y are kept
    if np.degrees(rotation_angle(correction)) > limits.max_rotation_deg or abs(shift) > limits.max_translation_m:
        return step, False
    aligned = np.eye(4)
    aligned[:3, :3] = correction @ step[:3, :3]
    aligned[:3, 3] = t + shift * n_t
    return aligned, True


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b (Rodrigues)."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        return np.eye(3)  # parallel (the antiparallel case cannot occur for two upward normals)
    k = axis / s
    k_cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    angle = np.arctan2(s, c)
    return np.eye(3) + np.sin(angle) * k_cross + (1.0 - np.cos(angle)) * k_cross @ k_cross


__all__ = ["GroundAlignment", "GroundFit", "align_to_ground", "fit_ground", "ransac_plane", "rotation_between"]
