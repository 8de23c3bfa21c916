"""Host geometry: the one implementation of FPS, kNN, the intensity mask and spherical Moran's I.

Used by training (the model's data pipeline), export, parity and the deployed runtime alike, so the
torch model and the ONNX graphs are always fed the very same indices (docs/design.md, "Data flow", "Formulas").
numpy + pykdtree + numba only; never torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pykdtree.kdtree import KDTree

from ._kernels import farthest_point_sample_exact, morans_i_kernel
from .config import ModelConfig

MORANS_EPS = 1e-6  # rad^2, keeps w_kj finite for points at the same angle (docs/design.md, "Formulas")
MORANS_FLAT = 1e-12  # sum of squared range deviations below which a patch scores 0


def farthest_point_sample(xyz: np.ndarray, m: int, start: int = 0) -> np.ndarray:
    """Exact FPS: ``m`` indices into ``xyz``; each pick is the point farthest from the picks before it.

    Deterministic: starts at index ``start`` (default 0, the first point of the input order) and
    breaks distance ties towards the smaller index. Distances are squared Euclidean in float64.
    """
    xyz = _points(xyz, "xyz")
    if not 1 <= m <= len(xyz):
        raise ValueError(f"cannot sample {m} points from {len(xyz)}")
    if not 0 <= start < len(xyz):
        raise ValueError(f"start index {start} outside 0..{len(xyz) - 1}")
    return farthest_point_sample_exact(xyz, m, start)


class KnnIndex:
    """A kd-tree over fixed reference points, built once and queried many times.

    pykdtree (OpenMP over the queries) answers 8192 x 8192, k = 16 in well under scipy cKDTree's
    time here (``snowlo bench`` prints both). Float32 distances, as the torch search.
    """

    def __init__(self, ref: np.ndarray):
        self.ref = np.ascontiguousarray(_points(ref, "ref"), dtype=np.float32)
        self.tree = KDTree(self.ref, leafsize=16)

    def query(self, query: np.ndarray, k: int) -> np.ndarray:
        """(len(query), k) int64 indices into the reference points, nearest first."""
        query = np.ascontiguousarray(_points(query, "query"), dtype=np.float32)
        if not 1 <= k <= len(self.ref):
            raise ValueError(f"k={k} needs 1..{len(self.ref)} reference points")
        _, idx = self.tree.query(query, k=k)
        return np.asarray(idx, dtype=np.int64).reshape(len(query), k)


def knn(ref: np.ndarray, query: np.ndarray, k: int) -> np.ndarray:
    """Indices into ``ref`` of the ``k`` nearest points of each query point, nearest first.

    Returns (len(query), k) int64. A query point that is also in ``ref`` finds itself first.
    """
    return KnnIndex(ref).query(query, k)


def intensity_mask(intensity: np.ndarray, ratio: float = 0.01) -> np.ndarray:
    """Paper eq. (mask): keep (True) iff I >= ratio * max(I); scale-free (KITTI 0..1, WADS 0..255)."""
    intensity = np.asarray(intensity, dtype=np.float64).reshape(-1)
    if intensity.size == 0:
        raise ValueError("intensity_mask: no points")
    if not np.isfinite(intensity).all():
        raise ValueError("intensity_mask: intensity has NaN or inf values")
    return intensity >= ratio * intensity.max()


def spherical_morans_i(xyz: np.ndarray, patches: np.ndarray) -> np.ndarray:
    """Global Moran's I of the range inside each patch (paper eqs. sa, wij; docs/design.md, "Formulas").

    ``patches`` is (S, M) indices into ``xyz``. Returns (S,) float32, computed in float64.
    w_kj = 1 / (dtheta^2 + dphi^2 + eps) for k != j with dtheta wrapped to (-pi, pi]; w_kk = 0.
    A patch with constant range (sum of squared deviations < 1e-12) scores 0.
    """
    xyz = _points(xyz, "xyz")
    patches = np.asarray(patches, dtype=np.int64)
    if patches.ndim != 2:
        raise ValueError(f"patches must be (S, M), got shape {patches.shape}")
    if len(patches) and (patches.min() < 0 or patches.max() >= len(xyz)):
        raise ValueError(f"patch indices outside 0..{len(xyz) - 1}")
    return morans_i_kernel(np.ascontiguousarray(xyz, dtype=np.float64), patches, MORANS_EPS, MORANS_FLAT).astype(np.float32)


@dataclass
class Pyramid:
    """All frame-constant host indices of one frame (docs/design.md, "Data flow").

    Level l points are ``xyz[level_points[l]]`` (level_points[0] = arange(N0)).
    - ``fps_idx[l-1]``   (N_l,)         indices of level l points into level l-1 (l = 1..3)
    - ``group_idx[l-1]`` (N_l, k_g)     level l-1 neighbours of each level l point (PointConv down)
    - ``patch_idx``      (N_3, M)       the M nearest l0 points of each l3 superpoint
    - ``up_idx[l]``      (N_l, 3)       3 nearest level l+1 points of each level l point (l = 0..2)
    - ``flow_idx[l]``    (N_l, k_f)     level l neighbours of each level l point (scene-flow PointConv)
    Rigid warps keep all of these valid, which is why they can be computed once per frame.
    """

    fps_idx: tuple[np.ndarray, np.ndarray, np.ndarray]
    group_idx: tuple[np.ndarray, np.ndarray, np.ndarray]
    patch_idx: np.ndarray
    up_idx: tuple[np.ndarray, np.ndarray, np.ndarray]
    flow_idx: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    level_points: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def build_pyramid(xyz: np.ndarray, config: ModelConfig) -> Pyramid:
    """FPS chain l0 -> l1 -> l2 -> l3 and every neighbour index the network needs."""
    xyz = _points(xyz, "xyz")
    n0 = config.points_per_level[0]
    if len(xyz) != n0:
        raise ValueError(f"frame has {len(xyz)} points, the configuration expects {n0} at l0")
    levels = [np.arange(n0, dtype=np.int64)]
    fps_idx = []
    for count in config.points_per_level[1:]:
        local = farthest_point_sample(xyz[levels[-1]], count)
        fps_idx.append(local)
        levels.append(levels[-1][local])
    pts = [xyz[lv] for lv in levels]
    tree = [KnnIndex(p) for p in pts]  # one kd-tree per level serves every search into it
    group_idx = tuple(tree[l - 1].query(pts[l], config.grouping_k) for l in (1, 2, 3))
    up_idx = tuple(tree[l + 1].query(pts[l], 3) for l in (0, 1, 2))
    flow_idx = tuple(tree[l].query(pts[l], config.flow_k) for l in range(4))
    patch_idx = tree[0].query(pts[3], config.patch_size)
    return Pyramid(tuple(fps_idx), group_idx, patch_idx, up_idx, flow_idx, tuple(levels))


@dataclass
class Frame:
    """One preprocessed scan with everything the encoder needs (float32 points, int64 indices)."""

    xyz: np.ndarray  # (N0, 3) float32
    normals: np.ndarray  # (N0, 3) float32
    intensity: np.ndarray  # (N0,) float32
    mask: np.ndarray  # (N0,) float32, 1 = keep (intensity mask, or all ones when disabled)
    morans_i: np.ndarray  # (N3,) float32, spherical Moran's I of each superpoint patch
    pyramid: Pyramid
    ground_plane: np.ndarray | None = None  # (4,) from preprocessing, for the runtime's ground alignment
    refinement_cloud: object | None = None  # refine.RefinementCloud, built by Odometry.prepare when refining
    point_times: object | None = None  # deskew.PointTimes: how the scan's per-point times were read (None: it has none)
    deskewed: bool = False  # its points were moved to the reference instant
    sweep: tuple | None = None  # (scan as taken, point times, interval) of a deskewed scan, for Odometry's deskew_again
    undeskewed: tuple | None = None  # (scan, interval, stamp) of a scan with times prepared before a step was known

    def level_xyz(self, level: int) -> np.ndarray:
        return self.xyz[self.pyramid.level_points[level]]

    def level_normals(self, level: int) -> np.ndarray:
        return self.normals[self.pyramid.level_points[level]]

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array of the frame under the input names of the graphs (runtime.graphs) and FrameInputs."""
        p = self.pyramid
        out = {
            "xyz": self.xyz,
            "normals": self.normals,
            "intensity": self.intensity,
            "mask": self.mask,
            "morans_i": self.morans_i,
            "patch_idx": p.patch_idx,
        }
        for i in range(3):
            out[f"fps_idx{i + 1}"] = p.fps_idx[i]
            out[f"group_idx{i + 1}"] = p.group_idx[i]
            out[f"up_idx{i}"] = p.up_idx[i]
        for i in range(4):
            out[f"flow_idx{i}"] = p.flow_idx[i]
        return out


def prepare_frame(xyz: np.ndarray, normals: np.ndarray, intensity: np.ndarray | None, config: ModelConfig) -> Frame:
    """Host side of one frame: pyramid indices, intensity mask and per-patch Moran's I.

    ``intensity=None`` (a scan without an intensity field) disables the mask: every point is kept.
    """
    xyz = _points(xyz, "xyz").astype(np.float32)
    normals = _points(normals, "normals").astype(np.float32)
    if normals.shape != xyz.shape:
        raise ValueError(f"normals {normals.shape} do not match points {xyz.shape}")
    if intensity is None:
        intensity = np.zeros(len(xyz), np.float32)
        keep = np.ones(len(xyz), bool)
    else:
        intensity = np.asarray(intensity, dtype=np.float32).reshape(-1)
        if len(intensity) != len(xyz):
            raise ValueError(f"{len(intensity)} intensities for {len(xyz)} points")
        keep = intensity_mask(intensity, config.mask_ratio) if config.use_mask else np.ones(len(xyz), bool)
    pyramid = build_pyramid(xyz, config)
    return Frame(
        xyz=xyz,
        normals=normals,
        intensity=intensity,
        mask=keep.astype(np.float32),
        morans_i=spherical_morans_i(xyz, pyramid.patch_idx),
        pyramid=pyramid,
    )


def _points(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{name} must be floating point, got {a.dtype}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has NaN or inf values")
    return a


__all__ = [
    "Frame",
    "Pyramid",
    "build_pyramid",
    "farthest_point_sample",
    "intensity_mask",
    "knn",
    "prepare_frame",
    "spherical_morans_i",
]
