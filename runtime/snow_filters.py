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

import numpy as np
from scipy.spatial import cKDTree

from .geometry import intensity_mask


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
