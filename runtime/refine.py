"""Refinement of each step by nearest-neighbour point-to-plane iterations (deployment; paper silent).

    warp the source cloud by T -> nearest target point q_i of each warped point (within max_distance_m)
    -> residual r_i = n_q . (T p_i - q_i) -> Geman-McClure weight w_i -> T = solve(w) T, until it settles

Each scan gets its own ``RefinementCloud``: every ``voxel_m`` voxel of the masked scan within ``range_m``, the
ground included, with PCA normals (voxels on a line have none and are left out). A coarse pass with a wider
reach first widens the basin; the lower robust cost wins among starts (the network's step, the prior).
Why each choice, and what was measured: docs/paper-silent.md ("refinement").
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from ._kernels import refine_equations_kernel
from .geometry import intensity_mask
from .nearest import NearestIndex
from .normals import normals_and_spread_at
from .solver import rotation_angle, transform_from_equations
from .voxels import voxel_downsample


@dataclass(frozen=True)
class Refinement:
    max_iterations: int = 30  # as ICP-po2pl; a converged step stops after 5-7 (a wrong first step of the network needs ~25)
    max_distance_m: float = 1.0  # a pair farther apart than this is no correspondence (ICP-po2pl's 1 m)
    kernel_m: float = 0.3  # Geman-McClure scale: a 0.3 m residual has weight 1/4
    min_update_m: float = 1e-4  # stop when an update moves no point within 10 m of the sensor by more than this
    # where each step's iterations start (Odometry.register): "both" refines from the network's step and
    # from the constant-velocity prior and keeps the lower cost; "network": the network's step where
    # the motion guard accepts it, else the prior; "prior": the prior alone (the network unused: an ablation)
    starts: Literal["both", "network", "prior"] = "both"
    # two starts this close (a point 10 m away moved by less, as min_update_m) end in the same basin: the network's
    # alone is refined (the iterations from the prior saved where the network agrees with it; 0.05 until 2026-12-22:
    # 0.3 took ~20 ms off a 10 Hz frame and changed no held-out set by more than 0.04 points, docs/paper-silent.md)
    same_start_m: float = 0.3
    # a wider first pass: from a start ~2 m off (a constant-velocity prior lost on an open road, a network step far
    # off) most true neighbours lie beyond max_distance_m and the iterations settle in a nearer, wrong basin (rural
    # snow: the fine pass from a near-zero prior 2 m short, at twice the cost of the true pose). A pass with this
    # reach, coarse_kernel_m scale and at most coarse_iterations finds the basin; the fine pass from its end competes
    # with the fine pass from the start on cost (refine_clouds). None: the fine pass alone.
    coarse_distance_m: float | None = 2.0
    coarse_kernel_m: float = 0.6
    coarse_iterations: int = 15
    # with several starts (Odometry's network step and prior), a start whose fine pass ends where an earlier start's
    # did (within same_start_m) gets no coarse pass of its own: the basin is known. True: every start gets one
    # (one pass more on most steps, as before 2026-12-21; docs/paper-silent.md has what each costs and finds)
    coarse_from_known_basins: bool = False
    # streaming, the target is the previous scan's cloud plus, where it has no point, the ground (within
    # map_ground_band_m of each scan's own ground plane) of the map_scans - 1 scans before it (local_map.py); 1: the previous scan alone
    map_scans: int = 5
    map_ground_band_m: float = 0.5
    # the cloud of each scan (RefinementCloud): ICP-po2pl's crop and normals (evaluation/baselines.py),
    # coarser voxels (a third of the points for the same accuracy on the held-out sets)
    range_m: float = 60.0
    min_range_m: float = 1.0  # nearer points are no-return markers or the vehicle itself (PreprocessConfig.min_range)
    voxel_m: float = 0.5
    normal_radius_m: float = 1.0
    normal_max_nn: int = 30
    min_neighbours: int = 5  # a voxel with fewer within normal_radius_m (itself included) has no reliable normal
    min_spread: float = 0.1  # middle / largest eigenvalue of its neighbourhood below this: a line, no normal
    # the lengths above are a car's, for a scan whose 90th-percentile range is scale_reference_m or more (every scan
    # of every outdoor set measured: 13.4-51 m). A smaller scene (a room: 4-12 m) scales voxel_m, normal_radius_m,
    # max_distance_m, kernel_m and the coarse pass's reach and scale with it, to min_scale of them at least
    # (for_scene; docs/paper-silent.md). None: the lengths as they are, whatever the scene
    scale_reference_m: float | None = 12.0
    min_scale: float = 0.25

    def __post_init__(self):
        positive = (self.max_distance_m, self.kernel_m, self.coarse_kernel_m, self.map_ground_band_m, self.range_m, self.voxel_m, self.normal_radius_m)
        if self.coarse_distance_m is not None and not self.coarse_distance_m > 0:
            raise ValueError(f"Refinement: coarse_distance_m must be positive or None, got {self.coarse_distance_m}")
        if self.starts not in ("both", "network", "prior"):
            raise ValueError(f"Refinement: starts must be 'both', 'network' or 'prior', got {self.starts!r}")
        if (
            self.max_iterations < 1
            or self.coarse_iterations < 1
            or self.map_scans < 1
            or not all(v > 0 for v in positive)
            or not self.min_update_m >= 0
            or not 0 <= self.min_range_m < self.range_m
            or not self.same_start_m >= 0
            or self.normal_max_nn < 3
            or not 0 <= self.min_spread <= 1
            or not 0 < self.min_scale <= 1
            or (self.scale_reference_m is not None and not self.scale_reference_m > 0)
        ):
            needs = "max_iterations, coarse_iterations and map_scans >= 1, positive distances, 0 <= min_range_m < range_m, min_update_m and same_start_m >= 0, "
            needs += "normal_max_nn >= 3, 0 <= min_spread <= 1, 0 < min_scale <= 1 and a positive scale_reference_m (or None)"
            raise ValueError(f"Refinement: needs {needs}, got {self}")

    def for_scene(self, range2: np.ndarray) -> Refinement:
        """These settings at the scale of a scan whose points lie at these squared ranges (within the crop): the
        lengths times its 90th-percentile range / scale_reference_m, within min_scale..1."""
        if self.scale_reference_m is None or not len(range2):
            return self
        scale = float(np.clip(np.sqrt(np.percentile(range2, 90)) / self.scale_reference_m, self.min_scale, 1.0))
        if scale == 1.0:
            return self
        lengths = ("voxel_m", "normal_radius_m", "max_distance_m", "kernel_m", "coarse_kernel_m")
        scaled = {name: getattr(self, name) * scale for name in lengths}
        if self.coarse_distance_m is not None:
            scaled["coarse_distance_m"] = self.coarse_distance_m * scale
        return replace(self, **scaled)


@dataclass
class RefinementCloud:
    """One scan's geometry for the refinement, built once and used as source and then as target."""

    xyz: np.ndarray  # (V, 3) float32 voxel means
    normals: np.ndarray  # (V, 3) float32, unit, facing the sensor
    index: NearestIndex | None  # over xyz, cells of the refinement's reach (nearest.py); None: no usable voxel
    settings: Refinement | None = None  # the refinement's settings at this scan's scale (Refinement.for_scene)


def refinement_cloud(xyz: np.ndarray, intensity: np.ndarray | None, config: Refinement = Refinement(), mask_ratio: float | None = None) -> RefinementCloud:
    """The scan's finite points from ``min_range_m`` to ``range_m`` that pass the intensity mask (``mask_ratio``, paper
    eq. mask; None or no intensity: all), as ``voxel_m`` voxel means with a defined normal, every length of ``config``
    at the scan's scale (Refinement.for_scene; the cloud's ``settings``)."""
    xyz = np.asarray(xyz)
    with np.errstate(invalid="ignore", over="ignore"):  # NaN or inf coordinates: a range never within the crop
        range2 = np.einsum("ij,ij->i", xyz, xyz)
        keep = (range2 <= config.range_m**2) & (range2 >= config.min_range_m**2)
    if mask_ratio is not None and intensity is not None and keep.any():
        keep &= intensity_mask(np.nan_to_num(np.asarray(intensity)), mask_ratio)
    config = config.for_scene(range2[keep])
    voxels, _ = voxel_downsample(xyz[keep], config.voxel_m)
    if len(voxels) < config.min_neighbours:  # nothing to register on: refine_clouds keeps the start
        return RefinementCloud(np.empty((0, 3), np.float32), np.empty((0, 3), np.float32), None, config)
    normals, spread, count = normals_and_spread_at(voxels, voxels, config.normal_radius_m, config.normal_max_nn, search="grid")
    usable = (count >= config.min_neighbours) & (spread >= config.min_spread)
    points = np.ascontiguousarray(voxels[usable], dtype=np.float32)
    return RefinementCloud(points, normals[usable].astype(np.float32), NearestIndex(points, config.max_distance_m) if len(points) else None, config)


@dataclass
class RefinedStep:
    pose: np.ndarray  # (4, 4) float64
    iterations: int
    inlier_fraction: float  # of the weighted source points, those with a neighbour within max_distance_m at the end
    cost: float = 1.0  # the weighted mean kernel loss at the end: rho(r) / rho(inf) in 0..1, 1 for no neighbour
    start: int = 0  # refine_from_starts: which of its starts the kept end came from
    coarse: bool = False  # and whether through the coarse pass


def refine_step(
    source_xyz: np.ndarray,
    source_weights: np.ndarray,
    target_xyz: np.ndarray,
    target_normals: np.ndarray,
    target_index: NearestIndex,
    initial: np.ndarray,
    config: Refinement = Refinement(),
) -> RefinedStep:
    """Refine ``initial`` (source into target) on the points: ``source_weights`` (N,) per point (zero:
    never used; refine_clouds gives every voxel 1); ``target_index`` is a NearestIndex over ``target_xyz``."""
    src = np.asarray(source_xyz, dtype=np.float64)
    base = np.asarray(source_weights, dtype=np.float64).reshape(-1)
    if len(base) != len(src):
        raise ValueError(f"refine_step: {len(src)} source points but {len(base)} weights")
    used = base > 0
    mean = base[used].mean() if used.any() else 0.0
    if not mean > 0 or not np.isfinite(mean):  # nothing to refine on: keep the start
        return RefinedStep(np.asarray(initial, dtype=np.float64).copy(), 0, 0.0)
    base = base / mean  # scale-free: the solve is, but the mean-1 weights keep pinv's rtol meaningful
    normals = np.ascontiguousarray(np.asarray(target_normals, dtype=np.float32)[target_index.order])

    def equations(pose):
        return _equations(src, base, target_index, normals, pose, config)

    pose, iterations = np.asarray(initial, dtype=np.float64).copy(), 0
    for iterations in range(1, config.max_iterations + 1):  # noqa: B007 (the count is returned)
        a, b, _, near = equations(pose)
        if near == 0:
            break
        update = transform_from_equations(a, b)
        pose = update @ pose
        if motion_at_10m(update) < config.min_update_m:
            break
    _, _, cost, near = equations(pose)  # at the pose returned
    return RefinedStep(pose, iterations, near / np.count_nonzero(used), cost / float(np.sum(base)))


def _equations(src: np.ndarray, weights: np.ndarray, grid: NearestIndex, sorted_normals: np.ndarray, pose: np.ndarray, config: Refinement):
    """Warp, nearest target voxel, residual, Geman-McClure weight, normal equations: one kernel pass. Returns
    (A, b, the weighted kernel loss summed, the count of points with a neighbour)."""
    cell = (grid.points, sorted_normals, grid.cell_start, grid.origin, grid.cell, grid.dims)
    return refine_equations_kernel(src, weights, pose, *cell, config.max_distance_m, config.kernel_m**2)


def fit_at(source: RefinementCloud, target: RefinementCloud, pose: np.ndarray, config: Refinement = Refinement()) -> tuple[float, float]:
    """How ``pose`` fits ``source`` into ``target``, scored as refine_from_starts scores an end: (the robust cost,
    RefinedStep.cost; the fraction of source voxels with a neighbour within reach, RefinedStep.inlier_fraction)."""
    if target.index is None or len(source.xyz) == 0:
        return 1.0, 0.0
    normals = np.ascontiguousarray(target.normals[target.index.order])
    weights = np.ones(len(source.xyz))
    _, _, cost, near = _equations(source.xyz.astype(np.float64), weights, target.index, normals, np.asarray(pose, dtype=np.float64), config)
    return float(cost) / len(weights), near / len(weights)


def motion_at_10m(transform: np.ndarray) -> float:
    """How far ``transform`` moves a point 10 m from the sensor, at most (translation + 10 m x angle)."""
    return float(np.linalg.norm(transform[:3, 3]) + 10.0 * rotation_angle(transform[:3, :3]))


def refine_clouds(source: RefinementCloud, target: RefinementCloud, initial: np.ndarray, config: Refinement = Refinement()) -> RefinedStep:
    """One scan's cloud into the previous one's from ``initial``: ``refine_from_starts`` with one start."""
    return refine_from_starts(source, target, [initial], config)


def refine_from_starts(source: RefinementCloud, target: RefinementCloud, starts: list[np.ndarray], config: Refinement = Refinement()) -> RefinedStep:
    """One scan's cloud into the previous one's, every voxel weighted alike, from each of ``starts`` in turn: the
    fine pass from the start; with ``coarse_distance_m``, where that fine pass found a basin no earlier pass did
    (or ``coarse_from_known_basins``), the coarse pass from the start, and the fine pass from the coarse pass's end
    where that lies in no known basin. Two ends closer than ``same_start_m`` are one basin. The end with the
    lowest cost is kept, its iterations counting all passes."""
    if target.index is None or len(target.xyz) == 0 or len(source.xyz) == 0:
        return RefinedStep(np.asarray(starts[0], dtype=np.float64).copy(), 0, 0.0)
    weights = np.ones(len(source.xyz))
    wide_reach = {"max_distance_m": config.coarse_distance_m, "kernel_m": config.coarse_kernel_m, "max_iterations": config.coarse_iterations}
    coarse_config = replace(config, **wide_reach) if config.coarse_distance_m is not None else None
    ends: list[RefinedStep] = []  # every fine pass's end

    def run(start: np.ndarray, pass_config: Refinement) -> RefinedStep:
        return refine_step(source.xyz, weights, target.xyz, target.normals, target.index, start, pass_config)

    def known(step: RefinedStep) -> bool:
        return any(motion_at_10m(np.linalg.inv(end.pose) @ step.pose) < config.same_start_m for end in ends)

    iterations = 0
    for which, start in enumerate(starts):
        fine = replace(run(start, config), start=which)
        iterations += fine.iterations
        new_basin = not known(fine)
        ends.append(fine)
        if coarse_config is None or not (new_basin or config.coarse_from_known_basins):
            continue
        wide = run(start, coarse_config)
        iterations += wide.iterations
        if not known(wide):
            from_coarse = replace(run(wide.pose, config), start=which, coarse=True)
            iterations += from_coarse.iterations
            ends.append(from_coarse)
    return replace(min(ends, key=lambda r: r.cost), iterations=iterations)


__all__ = ["RefinedStep", "Refinement", "RefinementCloud", "fit_at", "motion_at_10m", "refine_clouds", "refine_from_starts", "refine_step", "refinement_cloud"]
