"""Snow filters to compare with the intensity mask (paper Table snow-removal runtime): DROR and DSOR.

Both with their published default parameters:
- DROR (Charron et al. 2018): a point is kept iff it has >= ``min_neighbours`` (3) neighbours within
  SR = max(beta * r * alpha, SR_min), beta = 3, SR_min = 0.04 m, alpha = the sensor's horizontal
  angular resolution (rad).
- DSOR (Kurup & Bos 2021): mean distance d_p to the k = 4 nearest neighbours; global threshold
  T_g = mean(d) + s * std(d) with s = 0.01; a point is kept iff d_p <= T_g * rm * r_p, rm = 0.05.
Each returns a boolean keep-mask (True = scene) over the points of a whole scan.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..runtime.errors import UsageError
from ..runtime.geometry import intensity_mask


def dror(xyz: np.ndarray, alpha_rad: float, beta: float = 3.0, min_neighbours: int = 3, min_radius: float = 0.04) -> np.ndarray:
    r = np.linalg.norm(xyz[:, :2], axis=1)  # DROR uses the horizontal range
    radius = np.maximum(beta * r * alpha_rad, min_radius)
    counts = cKDTree(xyz).query_ball_point(xyz, radius, return_length=True, workers=-1)
    return counts - 1 >= min_neighbours  # the point itself is in its ball


def dsor(xyz: np.ndarray, k: int = 4, std_multiplier: float = 0.01, range_multiplier: float = 0.05) -> np.ndarray:
    dist, _ = cKDTree(xyz).query(xyz, k=k + 1, workers=-1)
    mean = dist[:, 1:].mean(axis=1)
    global_threshold = mean.mean() + std_multiplier * mean.std()
    r = np.linalg.norm(xyz, axis=1)
    return mean <= global_threshold * range_multiplier * r


def mask_filter(intensity: np.ndarray, ratio: float = 0.01) -> np.ndarray:
    return intensity_mask(intensity, ratio)


@dataclass
class FilterScore:
    ms_per_frame: float
    precision: float  # of the removed points, the share that is falling snow
    recall: float  # of the falling snow, the share removed


def score_snow_filters(data: str | Path, frames: int) -> tuple[str, int, dict[str, FilterScore]]:
    """Each filter against the labels of a labelled sequence (SemanticKITTI ``labels/``, as ``snowlo
    simulate`` writes): (sequence name, scans used, name -> score)."""
    from ..runtime.io import read_scan
    from ..runtime.sources import open_sequence
    from ..sim.simulator import FALLING_SNOW, SENSORS

    seq = open_sequence(data)
    if not hasattr(seq.frames, "paths"):
        raise UsageError(f"{data}: a {seq.kind} has no labels; snow filters are scored on a folder of scans with a labels/ folder")
    label_dir = seq.folder / "labels"
    if not label_dir.is_dir():
        raise UsageError(f"{label_dir}: no labels folder (SemanticKITTI .label files, as 'snowlo simulate' writes)")
    sim_meta = seq.folder / "simulation.json"
    sensor = SENSORS[json.loads(sim_meta.read_text())["sensor"]] if sim_meta.is_file() else SENSORS["hdl64"]
    alpha = 2 * np.pi / sensor.azimuth_steps
    methods: dict[str, Callable] = {
        "mask 0.005": lambda s: mask_filter(s.intensity, 0.005),
        "mask 0.01 (paper)": lambda s: mask_filter(s.intensity, 0.01),
        "mask 0.02": lambda s: mask_filter(s.intensity, 0.02),
        "DROR": lambda s: dror(s.xyz, alpha),
        "DSOR": lambda s: dsor(s.xyz),
    }
    ms: dict[str, list[float]] = {name: [] for name in methods}
    removed, hits, snow = dict.fromkeys(methods, 0), dict.fromkeys(methods, 0), 0
    used = seq.frames.paths[:frames]
    for path in used:
        scan = read_scan(path)
        labels = _labels(label_dir / (path.stem + ".label"), len(scan.xyz))
        is_snow = labels == FALLING_SNOW
        snow += int(is_snow.sum())
        for name, method in methods.items():
            t0 = time.perf_counter()
            dropped = ~method(scan)  # timed and scored from the same call
            ms[name].append((time.perf_counter() - t0) * 1e3)
            removed[name] += int(dropped.sum())
            hits[name] += int((dropped & is_snow).sum())
    scores = {name: FilterScore(float(np.median(ms[name])), hits[name] / max(removed[name], 1), hits[name] / max(snow, 1)) for name in methods}
    return seq.name, len(used), scores


@dataclass
class SnowStatistics:
    """What the snow in a labelled sequence looks like: to hold the simulator's snow against real snow (WADS)."""

    scans: int
    points_per_scan: float
    falling_share: float  # of all returns, label 110
    accumulated_share: float  # label 111
    falling_range_m: tuple[float, float, float]  # 5th, 50th, 95th percentile of the falling snow's range
    falling_intensity: tuple[float, float]  # median, 95th percentile, as a share of the scan's max intensity
    scene_intensity: float  # median of the other returns, as a share of the scan's max intensity
    falling_below_mask: float  # of the falling snow, the share under the paper's mask (1 % of max I)


def snow_statistics(data: str | Path, frames: int | None = None) -> SnowStatistics:
    """Falling / accumulated snow shares, the falling snow's ranges and intensities, over the labelled
    scans of ``data`` (a folder with velodyne/ and SemanticKITTI labels/, as WADS and ``snowlo simulate``)."""
    from ..runtime.io import read_scan
    from ..runtime.sources import open_sequence
    from ..sim.simulator import ACCUMULATED_SNOW, FALLING_SNOW

    seq = open_sequence(data)
    paths = getattr(seq.frames, "paths", [])[:frames]
    counts, falling_r, falling_i, scene_i = [], [], [], []
    falling = accumulated = 0
    for path in paths:
        scan = read_scan(path)
        labels = _labels(seq.folder / "labels" / (path.stem + ".label"), len(scan.xyz))
        relative = scan.intensity / max(float(scan.intensity.max()), 1e-12)
        is_falling = labels == FALLING_SNOW
        counts.append(len(labels))
        falling += int(is_falling.sum())
        accumulated += int((labels == ACCUMULATED_SNOW).sum())
        falling_r.append(np.linalg.norm(scan.xyz[is_falling], axis=1))
        falling_i.append(relative[is_falling])
        scene_i.append(relative[~is_falling & (labels != ACCUMULATED_SNOW)])
    r, i = np.concatenate(falling_r), np.concatenate(falling_i)
    total = sum(counts)
    return SnowStatistics(
        len(paths), total / max(len(paths), 1), falling / total, accumulated / total,
        tuple(float(v) for v in np.percentile(r, [5, 50, 95])) if len(r) else (float("nan"),) * 3,
        (float(np.median(i)), float(np.percentile(i, 95))) if len(i) else (float("nan"),) * 2,
        float(np.median(np.concatenate(scene_i))), float((i < 0.01).mean()) if len(i) else float("nan"),
    )  # fmt: skip


def _labels(label_file: Path, points: int) -> np.ndarray:
    if not label_file.is_file():
        raise UsageError(f"{label_file}: no label file (SemanticKITTI .label, uint32 per point)")
    labels = np.fromfile(label_file, dtype=np.uint32) & 0xFFFF
    if len(labels) != points:
        raise UsageError(f"{label_file}: {len(labels)} labels for {points} points")
    return labels
