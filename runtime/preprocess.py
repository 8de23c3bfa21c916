"""The paper's preprocessing (section IV-A; docs/design.md, "Data flow"), deterministic.

    drop points within 1 m of the sensor -> crop at 30 m -> remove ground (points within 0.5 m of the fitted ground plane)
    -> 0.2 m voxels -> sample to N0 (or fill up with raw points) -> normals at the kept points from raw-cloud
       neighbourhoods (hybrid radius 4 m, max_nn 50, oriented to the sensor), or from the voxels' 16 nearest

Normals are those of the raw cloud (as the paper computes them before downsampling) but are only
evaluated where they are needed: at the N0 kept points, with neighbourhoods searched in the raw
cloud. Open3D's ``estimate_normals`` computes them for every raw point, which is 15x the work here.
"""

from __future__ import annotations

import time
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from .config import ModelConfig
from .errors import SnowloError
from .geometry import Frame, prepare_frame
from .ground import GroundFit, fit_ground
from .io import Scan
from .nearest import NearestIndex
from .normals import CloudTree, estimate_normals_at
from .voxels import voxel_downsample


class PreprocessError(SnowloError, ValueError):
    """A scan that cannot be preprocessed; the message names the frame."""


class UnusableScan(PreprocessError):
    """A well-formed scan with too little in it to register (no finite points, too few voxels: a blocked
    sensor, a dropped packet). Streaming, ``Odometry.register`` coasts over it; any other PreprocessError
    (negative intensities) is the data's format and ends the run."""


@dataclass(frozen=True)
class PreprocessConfig:
    max_range: float = 30.0  # m, crop radius (paper IV-A)
    # m, nearer points are dropped with the non-finite ones: no-return markers at (0, 0, 0) (organised clouds,
    # e.g. Ouster's) and returns from the vehicle itself (nuScenes' roof), which move with the sensor and pull
    # a step towards zero motion; LiDARs measure nothing this close (docs/paper-silent.md)
    min_range: float = 1.0
    ground_band: float = 0.5  # m, points this close to the ground plane are removed
    voxel_size: float = 0.2  # m
    normal_radius: float = 4.0  # m, hybrid search radius
    normal_max_nn: int = 50
    normal_source: str = "raw"  # ModelConfig.normal_source: "raw" (normal_max_nn raw points) or "voxels"
    voxel_normal_nn: int = 16  # neighbours of a normal among the frame's voxels (normal_source "voxels")
    ground_fit: GroundFit = GroundFit()  # RANSAC, then least squares (runtime/ground.py)
    # drop the points the intensity mask would zero (I < ratio * max I of the cropped scan) before
    # voxelisation, so that they do not take places among the N0 points (None: keep them)
    drop_below_mask: float | None = None
    # drop voxels with fewer than isolated_neighbours others within isolated_radius: the few flakes
    # bright enough to pass the mask (WADS: ~2 % of them) stand alone in the air, every surface
    # voxel has neighbours (docs/paper-silent.md). None: keep them
    isolated_radius: float | None = 0.5  # m
    isolated_neighbours: int = 2
    seed: int = 0  # sampling seed: the same scan gives the same frame
    min_points: int = 256  # fewer points after voxelisation is an error (too little to register)

    @classmethod
    def for_model(cls, config: ModelConfig, **overrides) -> PreprocessConfig:
        """What training, export parity and the runtime use for a model: its crop radius, and with the
        mask on, the masked points dropped before voxelisation (docs/paper-silent.md)."""
        drop = config.mask_ratio if config.use_mask else None
        return cls(**{"max_range": config.range_scale, "drop_below_mask": drop, "normal_source": config.normal_source, **overrides})


@dataclass
class Preprocessed:
    xyz: np.ndarray  # (N0, 3) float32
    normals: np.ndarray  # (N0, 3) float32, unit, facing the sensor
    intensity: np.ndarray | None  # (N0,) float32 or None
    padded: int  # how many of the N0 points are raw points filled in (fewer than N0 voxels)
    ground_plane: np.ndarray | None  # (4,) a, b, c, d with a x + b y + c z + d = 0 (normal up), or None
    ground_kept: bool = False  # too little off the ground: this frame's points include the ground
    timings_ms: dict[str, float] = field(default_factory=dict)


def ground_plane(xyz: np.ndarray, cfg: PreprocessConfig = PreprocessConfig(), range2: np.ndarray | None = None) -> np.ndarray | None:
    """The ground plane of a scan: fitted to its points between min_range and max_range (``range2``: their squared
    ranges, where the caller has them)."""
    range2 = np.einsum("ij,ij->i", xyz, xyz) if range2 is None else range2
    return fit_ground(xyz[(range2 >= cfg.min_range**2) & (range2 <= cfg.max_range**2)], cfg.ground_fit)


def _usable(scan: Scan, cfg: PreprocessConfig) -> tuple[np.ndarray, np.ndarray]:
    """Which points preprocessing uses (finite, intensity too, beyond min_range), and every point's squared range."""
    range2 = np.einsum("ij,ij->i", scan.xyz, scan.xyz)  # NaN or inf where a coordinate is
    usable = np.isfinite(range2) & (range2 >= cfg.min_range**2)
    if scan.intensity is not None:
        usable &= np.isfinite(scan.intensity)
    return usable, range2


def _normal_reach(range2: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    return range2 <= (cfg.max_range + cfg.normal_radius) ** 2  # all that a kept point can reach


def raw_normal_tree(scan: Scan, cfg: PreprocessConfig = PreprocessConfig()) -> CloudTree | None:
    """The raw cloud that ``preprocess`` searches for the normals' neighbours (normal_source "raw"), with its
    kd-tree: built on another thread beside the rest of preprocessing (Odometry.prepare_timed). None otherwise."""
    if cfg.normal_source != "raw":
        return None
    usable, range2 = _usable(scan, cfg)
    return CloudTree(scan.xyz[usable & _normal_reach(range2, cfg)])


def preprocess(scan: Scan, num_points: int, cfg: PreprocessConfig = PreprocessConfig(), normal_tree: Future | None = None) -> Preprocessed:
    """``normal_tree``: a Future of ``raw_normal_tree(scan, cfg)`` being built beside (None: built here)."""
    t0 = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name: str) -> None:
        nonlocal t0
        now = time.perf_counter()
        timings[name] = (now - t0) * 1e3
        t0 = now

    xyz = scan.xyz
    usable, range2 = _usable(scan, cfg)
    if not usable.any():
        raise UnusableScan(f"{scan.name}: the scan has no finite points beyond {cfg.min_range:g} m (empty, all NaN, or all at the sensor)")
    every = usable.all()
    raw, range2 = (xyz, range2) if every else (xyz[usable], range2[usable])  # the common case: no copy
    intensity = (scan.intensity if every else scan.intensity[usable]) if scan.intensity is not None else None
    if intensity is not None and intensity.min() < 0:  # the mask's ratio rule and MPWP's I / max(I) need I >= 0
        raise PreprocessError(
            f"{scan.name}: intensity has negative values (min {intensity.min():g}); snowlo expects returns >= 0 "
            "(KITTI 0..1, Velodyne 0..255): rescale the field, or drop it to run without the mask"
        )
    # crop at max_range
    in_range = range2 <= cfg.max_range**2
    lap("crop")
    # ground removal
    plane = ground_plane(raw, cfg, range2)
    off_ground = np.abs(raw @ plane[:3] + plane[3]) >= cfg.ground_band if plane is not None else None
    lap("ground")
    keep, vox, vox_i = _surface_voxels(raw, intensity, in_range if off_ground is None else in_range & off_ground, cfg, lap)
    ground_kept = False
    if len(vox) < cfg.min_points and off_ground is not None:
        # a feature-poor frame (an open field: too little off the ground within the crop to register
        # on): keep the ground for this frame rather than fail the sequence (docs/paper-silent.md)
        keep, vox, vox_i = _surface_voxels(raw, intensity, in_range, cfg, lap)
        ground_kept = True
    if len(vox) < cfg.min_points:
        where = f"within {cfg.max_range:g} m" + (", ground included" if ground_kept else "")
        raise UnusableScan(f"{scan.name}: only {len(vox)} voxels {where} (need >= {cfg.min_points} to register){_mask_hint(intensity, in_range, cfg)}")
    kept = raw[keep]
    # sample / pad to exactly num_points, deterministically
    rng = np.random.default_rng(cfg.seed)
    if len(vox) >= num_points:
        pick = np.sort(rng.choice(len(vox), num_points, replace=False))
        padded = 0
        pts, pts_i = vox[pick], (vox_i[pick] if vox_i is not None else None)
    else:
        # fewer voxels than N0: fill up with distinct raw points of the kept (cropped, masked, non-ground
        # unless ground_kept) cloud, denser where the scan is dense; points repeat only if even those run out
        padded = num_points - len(vox)
        extra = np.sort(rng.choice(len(kept), padded, replace=len(kept) < padded))
        pts = np.concatenate([vox, kept[extra]])
        pts_i = np.concatenate([vox_i, intensity[keep][extra]]) if vox_i is not None else None
    lap("sample")
    # normals of the raw cloud at the kept points, oriented to the sensor (origin)
    if cfg.normal_source == "voxels":  # the frame's own voxels (the kept surfaces), not the raw cloud around them
        normals = estimate_normals_at(vox, pts, cfg.normal_radius, cfg.voxel_normal_nn)
    else:
        cloud = normal_tree.result() if normal_tree is not None else raw[_normal_reach(range2, cfg)]
        normals = estimate_normals_at(cloud, pts, cfg.normal_radius, cfg.normal_max_nn)
    lap("normals")
    return Preprocessed(
        xyz=pts.astype(np.float32),
        normals=normals.astype(np.float32),
        intensity=pts_i.astype(np.float32) if pts_i is not None else None,
        padded=padded,
        ground_plane=plane,
        ground_kept=ground_kept,
        timings_ms=timings,
    )


def _surface_voxels(raw, intensity, keep, cfg: PreprocessConfig, lap) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The points of ``keep`` that pass the mask (``drop_below_mask``), voxelised, isolated voxels
    dropped: (the kept points' mask, voxel means, voxel intensities)."""
    if cfg.drop_below_mask is not None and intensity is not None and keep.any():
        keep = keep & (intensity >= cfg.drop_below_mask * intensity[keep].max())
    if not keep.any():
        return keep, np.empty((0, 3)), (np.empty(0) if intensity is not None else None)
    # voxelise: the mean position and the mean intensity of each voxel
    vox, vox_i = voxel_downsample(raw[keep], cfg.voxel_size, intensity[keep] if intensity is not None else None)
    lap("voxel")
    if cfg.isolated_radius is not None and len(vox) > cfg.isolated_neighbours:
        vox32 = np.ascontiguousarray(vox, dtype=np.float32)
        near = NearestIndex(vox32, cfg.isolated_radius).count_within(vox32, cfg.isolated_radius, cfg.isolated_neighbours + 1)
        connected = near > cfg.isolated_neighbours  # the voxel itself is one of them
        vox, vox_i = vox[connected], (vox_i[connected] if vox_i is not None else None)
    lap("isolated")
    return keep, vox, vox_i


def _mask_hint(intensity, in_range, cfg: PreprocessConfig) -> str:
    """Where the mask took most of the cropped scan, say so: 1 % of one outlier's intensity is its threshold."""
    if cfg.drop_below_mask is None or intensity is None or not in_range.any():
        return ""
    inside = intensity[in_range]
    brightest = float(inside.max())
    dropped = float(np.mean(inside < cfg.drop_below_mask * brightest))
    if dropped < 0.5:
        return ""
    return (
        f"; the intensity mask dropped {dropped:.0%} of the points within {cfg.max_range:g} m (below {cfg.drop_below_mask:g} x the "
        f"brightest return, {brightest:g}): if that return is an outlier, run without the mask (snowlo run --no-mask)"
    )


def frame_from_scan(scan: Scan, config: ModelConfig, cfg: PreprocessConfig | None = None, preprocessed: Preprocessed | None = None) -> Frame:
    """Scan -> the encoder's frame, as training, parity, bench and the vehicle all make it: preprocess
    (``cfg``, default ``PreprocessConfig.for_model(config)``), then the pyramid, mask and Moran's I,
    with the scan's ground plane attached for the runtime's ground alignment."""
    pre = preprocessed or preprocess(scan, config.points_per_level[0], cfg or PreprocessConfig.for_model(config))
    frame = prepare_frame(pre.xyz, pre.normals, pre.intensity, config)
    frame.ground_plane = pre.ground_plane
    return frame
