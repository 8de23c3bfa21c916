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


# ----- snowlo run --map: the registered scans as one voxelised cloud


def test_the_world_map_is_the_voxel_means_of_the_points_moved_by_their_poses(rng):
    from snowlo.runtime.world_map import WorldMap

    poses = [se3(*rng.normal(0, 0.2, 3), t=rng.normal(0, 2.0, 3)) for _ in range(4)]
    clouds = [(rng.uniform(-5, 5, (500, 3)).astype(np.float32), rng.uniform(0, 1, 500).astype(np.float32)) for _ in poses]
    built = WorldMap(voxel_m=0.5)
    for pose, (xyz, intensity) in zip(poses, clouds):
        built.add(pose, xyz, intensity)
    literal: dict[tuple, list] = {}  # the slow reference: every point into the dict of its voxel
    for pose, (xyz, intensity) in zip(poses, clouds):
        for p, i in zip(xyz.astype(np.float64), intensity):
            world = pose[:3, :3] @ p + pose[:3, 3]
            literal.setdefault(tuple(np.floor(world / 0.5).astype(int)), []).append([*world, i])
    xyz, intensity = built.points()
    assert len(built) == len(literal) and not built.full
    expected = {k: np.mean(v, axis=0) for k, v in literal.items()}
    for p, i in zip(xyz, intensity):
        mean = expected[tuple(np.floor(p / 0.5).astype(int))]
        assert np.allclose(p, mean[:3], atol=1e-5) and i == pytest.approx(mean[3], abs=1e-5)
    bounded = WorldMap(voxel_m=0.5, max_points=300)  # the sibling: a limit, and the map stops growing at it
    for pose, (xyz, intensity) in zip(poses, clouds):
        bounded.add(pose, xyz, intensity)
    assert len(bounded) == 300 and bounded.full


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_map_files_are_binary_ply_and_pcd_that_open3d_and_snowlo_read_back(tmp_path, rng, suffix):
    o3d = pytest.importorskip("open3d")
    from snowlo.runtime.io import read_scan
    from snowlo.runtime.pointfiles import point_file_bytes

    xyz, intensity = rng.normal(0, 20, (1000, 3)), rng.uniform(0, 1, 1000)
    path = tmp_path / f"map{suffix}"
    path.write_bytes(point_file_bytes(suffix, xyz, intensity))
    scan, cloud = read_scan(path), o3d.io.read_point_cloud(str(path))
    assert np.allclose(scan.xyz, xyz, atol=1e-4) and np.allclose(scan.intensity, intensity, atol=1e-6)
    assert np.allclose(np.asarray(cloud.points), xyz, atol=1e-4)


@pytest.mark.parametrize("suffix", [".ply"])  # the PCD writer: the test above; one run through the CLI is enough
def test_snowlo_run_writes_a_map_that_open3d_and_snowlo_read_back(exported_small, tmp_path, suffix):
    import json

    o3d = pytest.importorskip("open3d")
    from snowlo.runtime.io import read_scan
    from snowlo.sim.simulator import SimConfig, write_sequence

    from .conftest import run_cli

    drive = write_sequence(tmp_path / "drive", SimConfig(frames=5, snow="none", seed=4))
    target = tmp_path / f"map{suffix}"
    out = run_cli("run", str(exported_small[1]), str(drive), "--out", str(tmp_path / "runs"), "--map", str(target), "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)["map"]
    cloud = o3d.io.read_point_cloud(str(target))
    scan = read_scan(target)
    assert summary["file"] == str(target) and summary["points"] == len(cloud.points) == len(scan.xyz) > 1000 and not summary["full"]
    assert np.allclose(np.asarray(cloud.points), scan.xyz, atol=1e-6) and scan.intensity is not None and np.isfinite(scan.intensity).all()
    again = run_cli("run", str(exported_small[1]), str(drive), "--out", str(tmp_path / "runs"), "--map", str(target))
    assert again.returncode == 2 and "already exists" in again.stderr
    small = run_cli("run", str(exported_small[1]), str(drive), "--out", str(tmp_path / "runs"), "--map", str(tmp_path / f"small{suffix}"),
                    "--map-points", "200", "--json")  # fmt: skip
    assert json.loads(small.stdout)["map"] == {"file": str(tmp_path / f"small{suffix}"), "points": 200, "full": True}
    for bad in (["--map", str(tmp_path / "map.xyz")], ["--map", str(tmp_path / "m.ply"), "--map-voxel", "0"]):
        refused = run_cli("run", str(exported_small[1]), str(drive), "--out", str(tmp_path / "none"), *bad)
        assert refused.returncode == 2 and not (tmp_path / "none").exists()
