"""runtime/nearest.py: the grid's k nearest neighbours are a brute-force search's, and pykdtree's on real scans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pykdtree.kdtree import KDTree

from snowlo.runtime.nearest import NearestIndex
from snowlo.runtime.normals import normals_and_spread_at


def brute_force(points: np.ndarray, query: np.ndarray, k: int, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Every pair's float32 squared distance; the k smallest per query within the bound, padded with (inf, N)."""
    diff = points[None, :, :].astype(np.float32) - query[:, None, :].astype(np.float32)
    d2 = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1] + diff[..., 2] * diff[..., 2]
    order = np.argsort(d2, axis=1, kind="stable")[:, :k]
    best = np.take_along_axis(d2, order, axis=1)
    found = best < np.float32(max_distance * max_distance)
    pad = k - best.shape[1]  # fewer points than k
    distance = np.pad(np.where(found, np.sqrt(best), np.inf), ((0, 0), (0, pad)), constant_values=np.inf).astype(np.float32)
    return distance, np.pad(np.where(found, order, len(points)), ((0, 0), (0, pad)), constant_values=len(points))


def check(points, query, cell, max_distance, k=1):
    index = NearestIndex(points, cell)
    distance, found_index = index.query(query, k, max_distance)
    want_distance, want_index = brute_force(points, query, k, max_distance)
    found = np.isfinite(want_distance)
    np.testing.assert_array_equal(np.isfinite(distance), found)
    np.testing.assert_array_equal(found_index[~found], len(points))
    # the same distances in the same order; the same neighbours unless two are equally near (then either is right)
    np.testing.assert_array_equal(distance[found], want_distance[found])
    d2 = ((points[found_index[found]].astype(np.float64) - np.repeat(query[:, None], k, axis=1)[found]) ** 2).sum(axis=1)
    np.testing.assert_allclose(np.sqrt(d2), want_distance[found], rtol=1e-6)
    # the count of points within the bound, up to enough: the brute force's
    diff = points[None, :, :] - query[:, None, :]
    d2 = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1] + diff[..., 2] * diff[..., 2]
    within = (d2 < np.float32(max_distance * max_distance)).sum(axis=1)
    for enough in (1, 3, len(points) + 1):
        np.testing.assert_array_equal(index.count_within(query, max_distance, enough), np.minimum(within, enough))
    if k == 1:
        nearest_distance, nearest_index = index.nearest(query, max_distance)
        np.testing.assert_array_equal(nearest_distance, distance[:, 0])
        np.testing.assert_array_equal(nearest_index, found_index[:, 0])


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 400),
    spread=st.sampled_from([0.3, 3.0, 40.0]),
    cell=st.sampled_from([0.25, 1.0, 2.0]),
    max_distance=st.sampled_from([0.5, 1.0, 2.0, 5.0, 500.0]),
    k=st.sampled_from([1, 1, 3, 30]),
)
def test_the_grid_finds_the_brute_force_nearest_points_within_the_bound(seed, n, spread, cell, max_distance, k):
    rng = np.random.default_rng(seed)
    points = (rng.normal(size=(n, 3)) * spread).astype(np.float32)
    # queries inside, near and far outside the cloud's box, and on the points themselves
    query = np.concatenate([rng.normal(size=(150, 3)) * spread * 1.5, rng.uniform(-3, 3, (20, 3)) * spread + 50, points[:10]]).astype(np.float32)
    check(points, query, cell, max_distance, k)


def test_surfaces_with_cells_smaller_and_larger_than_the_bound():
    rng = np.random.default_rng(1)
    ground = np.c_[rng.uniform(-30, 30, (3000, 2)), rng.normal(-1.7, 0.02, 3000)]
    wall = np.c_[rng.uniform(-30, 30, 800), np.full(800, 8.0), rng.uniform(-1.7, 3, 800)]
    points = np.concatenate([ground, wall]).astype(np.float32)
    query = (points[rng.choice(len(points), 600)] + rng.normal(scale=0.7, size=(600, 3))).astype(np.float32)
    for cell in (0.3, 1.0, 3.0):
        for max_distance in (0.2, 1.0, 2.0):
            for k in (1, 8, 50):
                check(points, query, cell, max_distance, k)


def test_a_sparse_cloud_in_a_large_box_gets_coarser_cells_and_the_same_answers():
    points = np.array([[0.0, 0.0, 0.0], [5000.0, 3000.0, 200.0], [0.5, 0.0, 0.0]], np.float32)
    index = NearestIndex(points, 0.1)
    assert int(np.prod(index.dims)) <= 64 * len(points) and index.cell > 0.1
    check(points, np.array([[0.2, 0.0, 0.0], [4999.0, 3000.0, 200.0], [100.0, 0.0, 0.0]], np.float32), 0.1, 1e5)


def test_empty_and_bad_input():
    distance, index = NearestIndex(np.empty((0, 3)), 1.0).nearest(np.zeros((2, 3)), 1.0)
    assert np.isinf(distance).all() and (index == 0).all()
    with pytest.raises(ValueError, match="NaN or inf"):
        NearestIndex(np.array([[0.0, np.nan, 0.0]]), 1.0)
    with pytest.raises(ValueError, match="cell_m must be positive"):
        NearestIndex(np.zeros((2, 3)), 0.0)
    with pytest.raises(ValueError, match=r"query must be \(Q, 3\)"):
        NearestIndex(np.zeros((2, 3)), 1.0).nearest(np.zeros((2, 2)), 1.0)
    with pytest.raises(ValueError, match="positive and finite"):
        NearestIndex(np.zeros((2, 3)), 1.0).nearest(np.zeros((2, 3)), np.inf)
    with pytest.raises(ValueError, match="k must be >= 1"):
        NearestIndex(np.zeros((2, 3)), 1.0).query(np.zeros((2, 3)), 0, 1.0)
    with pytest.raises(ValueError, match="search must be 'kdtree' or 'grid'"):
        normals_and_spread_at(np.zeros((4, 3)), np.zeros((1, 3)), 1.0, 3, search="octree")
    # a query with a NaN coordinate has no neighbour
    distance, index = NearestIndex(np.zeros((2, 3)), 1.0).nearest(np.array([[np.nan, 0.0, 0.0], [0.0, 0.0, 0.5]]), 1.0)
    assert np.isinf(distance[0]) and index[0] == 2 and distance[1] == np.float32(0.5)


def test_the_refinement_s_normals_and_nearest_voxels_are_pykdtree_s_on_a_simulated_scan():
    """As on the WADS scans below, on the simulator's street (runs wherever the tests run)."""
    from snowlo.evaluation.bench import simulated_scans
    from snowlo.runtime.voxels import voxel_downsample

    scans = simulated_scans(2)
    voxels = [voxel_downsample(s.xyz[np.linalg.norm(s.xyz, axis=1) <= 60], 0.5)[0].astype(np.float32) for s in scans]
    for grid, tree in zip(normals_and_spread_at(voxels[0], voxels[0], 1.0, 30, "grid"), normals_and_spread_at(voxels[0], voxels[0], 1.0, 30, "kdtree")):
        np.testing.assert_array_equal(grid, tree)  # normals, spreads and counts, to the bit
    warped = voxels[1] + np.float32([0.6, 0.02, 0.0])
    tree_distance, tree_index = KDTree(voxels[0], leafsize=16).query(warped, k=1)
    distance, index = NearestIndex(voxels[0], 1.0).nearest(warped, 1.0)
    near = tree_distance < 1.0
    assert near.mean() > 0.8
    np.testing.assert_array_equal(np.isfinite(distance), near)
    np.testing.assert_array_equal(index[near], tree_index[near])
    np.testing.assert_array_equal(distance[near], tree_distance[near])


WADS = Path(__file__).resolve().parents[2] / "shared" / "data" / "wads-10"


@pytest.mark.skipif(not WADS.exists(), reason="the WADS scans are not beside the checkout")
def test_pykdtree_s_answers_on_real_wads_scans_as_the_refinement_asks():
    """The refinement's two questions on real snowy scans: each voxel's 30 neighbours within 1 m for its
    normal (refinement_cloud), and each warped voxel's nearest voxel of the next scan within the 1 m and
    2 m reach (refine_step). The grid gives pykdtree's neighbours and distances."""
    from snowlo.runtime.io import read_scan
    from snowlo.runtime.refine import Refinement, refinement_cloud
    from snowlo.runtime.voxels import voxel_downsample

    scans = [read_scan(f) for f in sorted((WADS / "velodyne").glob("*.bin"))[:2]]
    voxels = voxel_downsample(scans[0].xyz[np.linalg.norm(scans[0].xyz, axis=1) <= 60], 0.5)[0].astype(np.float32)
    tree_distance, tree_index = KDTree(voxels, leafsize=16).query(voxels, k=30, distance_upper_bound=1.0)
    distance, index = NearestIndex(voxels, 1.0).query(voxels, 30, 1.0)
    np.testing.assert_array_equal(index, tree_index)
    np.testing.assert_array_equal(distance, tree_distance)

    clouds = [refinement_cloud(s.xyz, s.intensity, Refinement(), 0.01) for s in scans]
    warped = clouds[0].xyz + np.float32([1.3, 0.05, 0.0])  # about the vehicle's step between them
    tree_distance, tree_index = KDTree(clouds[1].xyz, leafsize=16).query(warped, k=1)
    for reach in (1.0, 2.0):
        distance, index = clouds[1].index.nearest(warped, reach)
        near = tree_distance < reach
        assert near.mean() > 0.5
        np.testing.assert_array_equal(np.isfinite(distance), near)
        np.testing.assert_array_equal(index[near], tree_index[near])
        np.testing.assert_array_equal(distance[near], tree_distance[near])
