"""Host geometry against slow literal references written here."""

from __future__ import annotations

import math

import numpy as np
import pytest

from snowlo.runtime.config import ModelConfig
from snowlo.runtime.geometry import (
    build_pyramid,
    farthest_point_sample,
    intensity_mask,
    knn,
    prepare_frame,
    spherical_morans_i,
)

from .conftest import scene_points


# ---------- Moran's I: literal double loop ----------
def morans_literal(xyz: np.ndarray, patch: np.ndarray) -> float:
    pts = xyz[patch].astype(np.float64)
    m = len(pts)
    r = [math.sqrt(x * x + y * y + z * z) for x, y, z in pts]
    th = [math.atan2(y, x) for x, y, _ in pts]
    ph = [math.asin(z / rr) for (_, _, z), rr in zip(pts, r)]
    rbar = sum(r) / m
    den = sum((rk - rbar) ** 2 for rk in r)
    if den < 1e-12:
        return 0.0
    num = wsum = 0.0
    for k in range(m):
        for j in range(m):
            if k == j:
                continue
            dth = th[k] - th[j]
            while dth > math.pi:
                dth -= 2 * math.pi
            while dth <= -math.pi:
                dth += 2 * math.pi
            w = 1.0 / (dth**2 + (ph[k] - ph[j]) ** 2 + 1e-6)
            wsum += w
            num += w * (r[k] - rbar) * (r[j] - rbar)
    return (m / wsum) * num / den


def test_morans_i_matches_literal_double_loop(rng):
    xyz = rng.normal(size=(300, 3)) * [10, 10, 2]
    patches = np.stack([rng.choice(300, 20, replace=False) for _ in range(6)])
    got = spherical_morans_i(xyz, patches)
    want = np.array([morans_literal(xyz, p) for p in patches])
    assert got.dtype == np.float32 and got.shape == (6,)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_morans_i_patch_straddling_azimuth_pi(rng):
    # points just either side of the -x axis: azimuths near +pi and -pi are neighbours, not 2 pi apart
    ang = np.pi + rng.uniform(-0.05, 0.05, 24)
    r = 10 + np.linspace(0, 3, 24)  # range varies smoothly with azimuth -> strong positive autocorrelation
    order = np.argsort(ang)
    r = r[np.argsort(order)]
    xyz = np.c_[r * np.cos(ang), r * np.sin(ang), rng.uniform(-0.2, 0.2, 24)]
    assert (np.arctan2(xyz[:, 1], xyz[:, 0]) > 0).any() and (np.arctan2(xyz[:, 1], xyz[:, 0]) < 0).any()
    patches = np.arange(24)[None]
    got = spherical_morans_i(xyz, patches)[0]
    assert got == pytest.approx(morans_literal(xyz, patches[0]), rel=1e-5)
    # without wrapping, the pairs across the seam would get ~0 weight; with it the score is clearly positive
    assert got > 0.3


def test_morans_i_constant_range_patch_scores_zero(rng):
    ang = rng.uniform(-1, 1, 16)
    xyz = np.c_[5 * np.cos(ang), 5 * np.sin(ang), np.zeros(16)]  # all at range 5
    assert spherical_morans_i(xyz, np.arange(16)[None])[0] == 0.0
    assert morans_literal(xyz, np.arange(16)) == 0.0


# ---------- intensity mask ----------
def test_intensity_mask_rule():
    i = np.array([0.0, 0.9, 1.0, 1.1, 50.0, 100.0])
    keep = intensity_mask(i)  # tau = 0.01 * 100 = 1.0
    assert keep.dtype == bool
    assert keep.tolist() == [False, False, True, True, True, True]
    # scale-free: the same cloud in 0..1 units gives the same mask
    assert intensity_mask(i / 100.0).tolist() == keep.tolist()
    assert intensity_mask(i, ratio=0.5).tolist() == [False, False, False, False, True, True]
    with pytest.raises(ValueError, match="NaN"):
        intensity_mask(np.array([1.0, np.nan]))


# ---------- FPS ----------
def test_fps_each_pick_is_farthest_from_earlier_picks(rng):
    xyz, _ = scene_points(3000, rng)
    idx = farthest_point_sample(xyz, 400)
    assert idx.dtype == np.int64 and len(set(idx.tolist())) == 400
    assert idx[0] == 0  # documented start
    d = np.full(len(xyz), np.inf)
    for s in range(len(idx)):
        if s > 0:
            assert d[idx[s]] == d.max(), f"pick {s} is not the farthest point"
            assert idx[s] == np.argmax(d)  # ties -> smallest index
        d = np.minimum(d, ((xyz - xyz[idx[s]]) ** 2).sum(1))


def test_fps_is_deterministic_and_honours_start(rng):
    xyz = rng.normal(size=(1000, 3))
    a = farthest_point_sample(xyz, 100, start=17)
    assert a[0] == 17
    np.testing.assert_array_equal(a, farthest_point_sample(xyz, 100, start=17))
    with pytest.raises(ValueError):
        farthest_point_sample(xyz, 1001)


# ---------- kNN ----------
def test_knn_sets_and_order_match_brute_force(rng):
    ref = rng.normal(size=(500, 3))
    query = rng.normal(size=(80, 3))
    got = knn(ref, query, 7)
    d = ((query[:, None] - ref[None]) ** 2).sum(-1)
    want = np.argsort(d, axis=1, kind="stable")[:, :7]
    assert got.dtype == np.int64 and got.shape == (80, 7)
    np.testing.assert_array_equal(got, want)
    assert knn(ref, ref[:5], 1)[:, 0].tolist() == [0, 1, 2, 3, 4]


# ---------- pyramid ----------
def test_pyramid_indices_are_consistent(rng, small_cfg):
    cfg = small_cfg
    xyz, normals = scene_points(cfg.points_per_level[0], rng)
    p = build_pyramid(xyz, cfg)
    sizes = cfg.points_per_level
    for l in (1, 2, 3):
        assert p.fps_idx[l - 1].shape == (sizes[l],)
        assert p.fps_idx[l - 1].max() < sizes[l - 1]
        np.testing.assert_array_equal(p.level_points[l], p.level_points[l - 1][p.fps_idx[l - 1]])
        assert p.group_idx[l - 1].shape == (sizes[l], cfg.grouping_k)
        assert p.group_idx[l - 1].max() < sizes[l - 1]
    for l in range(3):
        assert p.up_idx[l].shape == (sizes[l], 3) and p.up_idx[l].max() < sizes[l + 1]
    for l in range(4):
        assert p.flow_idx[l].shape == (sizes[l], cfg.flow_k)
        np.testing.assert_array_equal(p.flow_idx[l][:, 0], np.arange(sizes[l]))  # self first
    assert p.patch_idx.shape == (sizes[3], cfg.patch_size)
    np.testing.assert_array_equal(p.patch_idx[:, 0], p.level_points[3])  # a superpoint is in its own patch
    frame = prepare_frame(xyz, normals, np.linspace(0, 1, len(xyz)), cfg)
    assert frame.mask.dtype == np.float32 and frame.mask.min() == 0.0
    assert frame.morans_i.shape == (sizes[3],)


def test_pyramid_rejects_wrong_point_count(rng):
    with pytest.raises(ValueError, match="expects 8192"):
        build_pyramid(rng.normal(size=(100, 3)), ModelConfig())


@pytest.mark.slow  # every kernel compiled cold in a fresh cache: ~40 s
def test_snowlo_compile_fills_the_kernel_cache_that_a_later_process_loads(tmp_path):
    # cold start: the kernels compile once (snowlo compile, run by scripts/setup.sh) into numba's
    # on-disk cache; a new process preparing a frame then compiles nothing
    import os
    import subprocess
    import sys
    import textwrap

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    done = subprocess.run([sys.executable, "-m", "snowlo", "compile"], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    kernels = {
        "_fps_kernel",
        "pca_normals",
        "smallest_eigenvector",
        "morans_i_kernel",
        "grid_nearest_kernel",
        "grid_knn_kernel",
        "deskew_kernel",
        "refine_equations_kernel",
        "voxel_means_kernel",
        "grid_count_within_kernel",
        "voxel_map_kernel",
        "voxel_map_rehash_kernel",
    }
    assert "compiled _fps_kernel, pca_normals, smallest_eigenvector, morans_i_kernel, grid_nearest_kernel, grid_knn_kernel" in done.stdout
    assert {f.name.split(".")[1].split("-")[0] for f in (tmp_path / "cache").rglob("*.nbi")} == kernels
    probe = textwrap.dedent(
        """
        import numpy as np
        from snowlo.runtime import _kernels as k
        from snowlo.runtime.config import ModelConfig
        from snowlo.runtime.io import Scan
        from snowlo.runtime.preprocess import frame_from_scan
        from snowlo.runtime.refine import refinement_cloud
        from snowlo.sim.synthetic import scene_points
        xyz, _ = scene_points(20000, np.random.default_rng(0))
        frame_from_scan(Scan(xyz.astype(np.float32), np.ones(len(xyz), np.float32)), ModelConfig.small())
        cloud = refinement_cloud(xyz.astype(np.float32), None)  # its normals and its index: the grid search
        cloud.index.nearest(cloud.xyz, 1.0)
        kernels = (k._fps_kernel, k.pca_normals, k.smallest_eigenvector, k.morans_i_kernel, k.grid_nearest_kernel, k.grid_knn_kernel)
        for f in (*kernels, k.voxel_means_kernel, k.grid_count_within_kernel):
            print(f.__name__, sum(f.stats.cache_hits.values()), sum(f.stats.cache_misses.values()))
        """
    )
    loaded = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True)
    assert loaded.returncode == 0, loaded.stderr
    for line in loaded.stdout.splitlines():
        name, hits, misses = line.split()
        assert int(misses) == 0, line  # nothing compiled: loaded from the cache
        assert int(hits) >= 1 or name == "smallest_eigenvector", line  # (that one is called from pca_normals' compiled code only)
