"""Refinement of each step by nearest-neighbour point-to-plane iterations (deployment; paper silent).

The network's coarse-to-fine estimate ends with one weighted point-to-plane solve per level against
its predicted pseudo targets D_l = P_l + SF_l (paper III-C). On scenes unlike its training data the
scene flow is what fails first (docs/accuracy.md: "network only"), while the geometry it is solved
against is still there. So the deployed step is refined by a few iterations of the same solve
(solver.py, paper eq. svd) against the target's own level-0 points:

    warp P_0 by T -> nearest neighbour q_i of each warped point in Q_0 (the kd-tree the cost volume
    built) -> residual r_i = n_q . (T p_i - q_i) along the target's normal -> weight
    w_i = mask_i * W_i * rho(r_i) -> T = solve(w) T, until the update is below ``min_update_m``.

W is the network's predicted point weight (PPWP), normalised to mean 1; rho is a Geman-McClure kernel
(as KISS-ICP uses) so that snow the mask missed, moving cars and wrong neighbours fade out instead of
pulling; pairs farther apart than ``max_distance_m`` get weight 0. The iteration starts from the
network's step, or, when the motion guard already finds that step implausible, from the
constant-velocity prior (a wrong start ends in a wrong basin). ``Odometry(refinement=None)`` or
``snowlo run --no-refine`` is the network's step alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .solver import rotation_angle, solve_point_to_plane, transform_points


@dataclass(frozen=True)
class Refinement:
    max_iterations: int = 10
    max_distance_m: float = 1.0  # a pair farther apart than this is no correspondence (ICP-po2pl's 1 m)
    kernel_m: float = 0.3  # Geman-McClure scale: a 0.3 m residual has weight 1/4
    min_update_m: float = 1e-4  # stop when an update moves no point within 10 m of the sensor by more than this
    use_network_weights: bool = True  # W of the network (PPWP) in the weights; False: mask and kernel only

    def __post_init__(self):
        if self.max_iterations < 1 or not self.max_distance_m > 0 or not self.kernel_m > 0 or not self.min_update_m >= 0:
            raise ValueError(f"Refinement: needs max_iterations >= 1 and positive distances, got {self}")


@dataclass
class RefinedStep:
    pose: np.ndarray  # (4, 4) float64
    iterations: int
    inlier_fraction: float  # of the weighted source points, those with a neighbour within max_distance_m at the end


def refine_step(
    source_xyz: np.ndarray,
    source_weights: np.ndarray,
    target_xyz: np.ndarray,
    target_normals: np.ndarray,
    target_tree,
    initial: np.ndarray,
    config: Refinement = Refinement(),
) -> RefinedStep:
    """Refine ``initial`` (source into target) on the points: ``source_weights`` (N,) already holds
    mask x W (zero: never used); ``target_tree`` answers ``query(points, k=1) -> (distances, indices)``
    over ``target_xyz`` (pykdtree, as geometry.KnnIndex keeps it)."""
    src = np.asarray(source_xyz, dtype=np.float64)
    base = np.asarray(source_weights, dtype=np.float64).reshape(-1)
    if len(base) != len(src):
        raise ValueError(f"refine_step: {len(src)} source points but {len(base)} weights")
    used = base > 0
    mean = base[used].mean() if used.any() else 0.0
    if not mean > 0 or not np.isfinite(mean):  # nothing to refine on: keep the start
        return RefinedStep(np.asarray(initial, dtype=np.float64).copy(), 0, 0.0)
    base = base / mean  # scale-free: the solve is, but the mean-1 weights keep pinv's rtol meaningful
    tgt, normals = np.asarray(target_xyz, dtype=np.float64), np.asarray(target_normals, dtype=np.float64)
    pose = np.asarray(initial, dtype=np.float64).copy()
    k2, iterations = config.kernel_m**2, 0
    for iterations in range(1, config.max_iterations + 1):  # noqa: B007 (the count is returned)
        warped = transform_points(pose, src)
        distance, nearest = target_tree.query(warped.astype(np.float32), k=1)
        nearest = np.asarray(nearest, dtype=np.int64).reshape(-1)
        near = np.asarray(distance).reshape(-1) < config.max_distance_m
        n, q = normals[nearest], tgt[nearest]
        residual = np.einsum("ij,ij->i", n, warped - q)
        weights = base * near * (k2 / (k2 + residual**2)) ** 2  # Geman-McClure IRLS weight
        if not np.any(weights > 0):
            break
        update = solve_point_to_plane(warped, q, n, weights)
        pose = update @ pose
        if np.linalg.norm(update[:3, 3]) + 10.0 * rotation_angle(update[:3, :3]) < config.min_update_m:
            break
    inliers = float(np.count_nonzero(near & used) / np.count_nonzero(used))
    return RefinedStep(pose, iterations, inliers)


__all__ = ["RefinedStep", "Refinement", "refine_step"]
