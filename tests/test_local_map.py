"""runtime/local_map.py: the refinement's streaming target against a literal construction, and in Odometry."""

from __future__ import annotations

import numpy as np
import pytest

from snowlo.runtime.local_map import LocalMap
from snowlo.runtime.refine import Refinement, RefinementCloud

from .conftest import se3


def cloud(rng: np.random.Generator, n: int) -> RefinementCloud:
    """Half of the points near the ground z = -1.7 (some beyond a 0.5 m band), half on walls and posts."""
    ground = np.c_[rng.uniform(-40, 40, (n // 2, 2)), -1.7 + rng.uniform(-0.8, 0.8, n // 2)]
    above = rng.uniform([-40, -40, -1.0], [40, 40, 4.0], (n - n // 2, 3))
    xyz = np.concatenate([ground, above]).astype(np.float32)
    normals = rng.normal(size=(n, 3))
    return RefinementCloud(xyz, (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32), None)


def literal_target(scans, band: float, voxel: float, range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Point by point: the newest scan's cloud, then each older scan's ground points (newer first) into
    the newest frame, within range, in a voxel no point so far holds."""
    (newest, newest_pose, _), *older = scans[::-1]
    points, normals = list(newest.xyz.astype(np.float64)), list(newest.normals.astype(np.float64))
    taken = {tuple(np.floor(p / voxel).astype(int)) for p in points}
    for c, pose, plane in older:
        relative = np.linalg.inv(newest_pose) @ pose
        for p, n in zip(c.xyz.astype(np.float64), c.normals.astype(np.float64)):
            if plane is None or abs(p @ plane[:3] + plane[3]) >= band:
                continue
            q = relative[:3, :3] @ p + relative[:3, 3]
            cell = tuple(np.floor(q / voxel).astype(int))
            if q @ q <= range_m**2 and cell not in taken:
                taken.add(cell)
                points.append(q), normals.append(relative[:3, :3] @ n)
    return np.array(points), np.array(normals)


def test_the_map_is_the_newest_scan_and_the_ground_of_the_older_ones_where_it_has_none():
    rng = np.random.default_rng(4)
    plane = np.array([0.0, 0.0, 1.0, 1.7])  # z = -1.7 in each scan's own frame
    poses = [np.eye(4), se3(rz=0.05, t=(1.5, 0.2, 0.0)), se3(rz=0.12, t=(3.1, 0.5, 0.05)), se3(rz=0.2, t=(4.4, 1.1, 0.1))]
    scans = [(cloud(rng, 3000), pose, plane if i != 1 else None) for i, pose in enumerate(poses)]  # scan 1: no ground plane
    local = LocalMap(scans=3, ground_band_m=0.5, voxel_m=0.5, range_m=30.0, reach_m=1.0)
    for c, pose, p in scans:
        local.add(c, pose, p)
    assert len(local) == 3  # the oldest scan has left the map
    target = local.target()
    expected_xyz, expected_normals = literal_target(scans[1:], 0.5, 0.5, 30.0)
    assert len(expected_xyz) > len(scans[-1][0].xyz) + 100  # the older ground is there, and is what is tested
    np.testing.assert_allclose(target.xyz, expected_xyz, atol=1e-4)
    np.testing.assert_allclose(target.normals, expected_normals, atol=1e-5)
    d, i = target.index.nearest(target.xyz[::97], 0.1)  # the index is over the map's points
    assert np.all(d < 1e-6) and np.array_equal(i, np.arange(0, len(target.xyz), 97))
    # in the map's points, the newest scan's cloud comes first and whole
    np.testing.assert_array_equal(target.xyz[: len(scans[-1][0].xyz)], scans[-1][0].xyz)


def test_one_scan_is_the_previous_cloud_itself_and_reset_empties_the_map():
    rng = np.random.default_rng(5)
    c = cloud(rng, 500)
    local = LocalMap(scans=1, ground_band_m=0.5, voxel_m=0.5, range_m=60.0, reach_m=1.0)
    local.add(cloud(rng, 500), np.eye(4), np.array([0.0, 0.0, 1.0, 1.7]))
    local.add(c, se3(t=(1.0, 0.0, 0.0)), np.array([0.0, 0.0, 1.0, 1.7]))
    assert len(local) == 1 and local.target() is c
    local.reset()
    assert len(local) == 0


def test_odometry_streams_into_the_map_and_starts_afresh_after_reset(exported_small):
    from snowlo.runtime.io import Scan
    from snowlo.runtime.odometry import Odometry
    from snowlo.sim.simulator import SimConfig, Simulator

    _, model_dir = exported_small
    sim = Simulator(SimConfig(frames=4, seed=3, snow="none"))
    scans = [Scan(points[:, :3], points[:, 3]) for points, _ in map(sim.scan, range(4))]
    odo = Odometry(model_dir, threads=1)
    poses = [odo.register(s) for s in scans]
    assert len(odo.local_map) == 4 and len(odo.local_map.target().xyz) > len(odo._previous.frame.refinement_cloud.xyz)
    truth = np.linalg.inv(sim.poses[0]) @ sim.poses[3]
    assert np.linalg.norm(poses[-1][:3, 3] - truth[:3, 3]) < 0.1  # three steps of ~1 m each, against the map
    odo.reset()
    assert len(odo.local_map) == 0
    plain = Odometry(model_dir, threads=1, refinement=None)
    assert plain.local_map is None
    with pytest.raises(ValueError, match="no refinement cloud"):  # a frame prepared without one, as a refining odometry's input
        odo.register_frame(plain.prepare(scans[0]))
    with pytest.raises(ValueError, match="map_scans"):
        Refinement(map_scans=0)
