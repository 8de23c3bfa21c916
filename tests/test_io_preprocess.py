"""Scan readers, the paper's preprocessing, pose files and datasets, on real files."""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import open3d as o3d
import pytest

from snowlo.runtime.io import Scan, ScanError, list_scans, read_scan
from snowlo.runtime.poses import PoseFileError, format_kitti, format_tum, read_poses
from snowlo.runtime.preprocess import PreprocessConfig, PreprocessError, preprocess, raw_normal_tree
from snowlo.runtime.sources import DatasetError, open_sequence
from snowlo.sim.synthetic import scene_points, se3


def _cloud(rng, n=60000):
    xyz, _ = scene_points(n, rng)
    return xyz.astype(np.float32), rng.uniform(1, 255, n).astype(np.float32)


def test_kitti_bin_round_trip_and_bad_size(tmp_path, rng):
    xyz, i = _cloud(rng, 1000)
    np.c_[xyz, i].astype(np.float32).tofile(tmp_path / "a.bin")
    scan = read_scan(tmp_path / "a.bin")
    np.testing.assert_array_equal(scan.xyz, xyz)
    np.testing.assert_array_equal(scan.intensity, i)
    (tmp_path / "bad.bin").write_bytes(b"\0" * 17)
    with pytest.raises(ScanError, match=r"bad\.bin: size 17 bytes is not a multiple of 16"):
        read_scan(tmp_path / "bad.bin")


def test_nuscenes_pcd_bin_has_five_columns(tmp_path, rng):
    # x, y, z, intensity, ring: 400 points fill a multiple of 16 bytes too, so only the name can tell
    xyz, i = _cloud(rng, 400)
    rows = np.c_[xyz, i, rng.integers(0, 32, 400)].astype(np.float32)
    rows.tofile(tmp_path / "n015-2018__LIDAR_TOP__1.pcd.bin")
    scan = read_scan(tmp_path / "n015-2018__LIDAR_TOP__1.pcd.bin")
    np.testing.assert_array_equal(scan.xyz, rows[:, :3])
    np.testing.assert_array_equal(scan.intensity, rows[:, 3])
    rows[:3].tofile(tmp_path / "renamed.bin")  # 60 bytes: not KITTI's 16-byte rows
    with pytest.raises(ScanError, match=r"renamed\.bin: size 60 bytes is not a multiple of 16 .* must keep its \.pcd\.bin name"):
        read_scan(tmp_path / "renamed.bin")
    (tmp_path / "cut.pcd.bin").write_bytes(rows.tobytes()[:-4])
    with pytest.raises(ScanError, match=r"cut\.pcd\.bin: size 7996 bytes is not a multiple of 20"):
        read_scan(tmp_path / "cut.pcd.bin")
    assert [p.name for p in list_scans(tmp_path)] == ["cut.pcd.bin", "n015-2018__LIDAR_TOP__1.pcd.bin", "renamed.bin"]


def test_npy_pcd_ply_with_and_without_intensity(tmp_path, rng):
    xyz, i = _cloud(rng, 500)
    np.save(tmp_path / "a.npy", np.c_[xyz, i])
    np.save(tmp_path / "b.npy", xyz)
    assert read_scan(tmp_path / "a.npy").intensity is not None
    with pytest.warns(UserWarning, match="no intensity field; the intensity mask is disabled"):
        assert read_scan(tmp_path / "b.npy").intensity is None
    np.save(tmp_path / "c.npy", np.zeros((5, 2)))
    with pytest.raises(ScanError, match=r"c\.npy: expected an N x 3, N x 4 or N x 5 array"):
        read_scan(tmp_path / "c.npy")
    for suffix in (".pcd", ".ply"):
        cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz))
        cloud.point.intensity = o3d.core.Tensor(i[:, None])
        o3d.t.io.write_point_cloud(str(tmp_path / f"i{suffix}"), cloud)
        scan = read_scan(tmp_path / f"i{suffix}")
        np.testing.assert_allclose(scan.intensity, i)
        plain = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
        o3d.io.write_point_cloud(str(tmp_path / f"p{suffix}"), plain)
        with pytest.warns(UserWarning):
            scan = read_scan(tmp_path / f"p{suffix}")
        assert scan.intensity is None and len(scan.xyz) == 500
        # text variants as Open3D writes them (PLY text keeps 6 significant digits)
        o3d.t.io.write_point_cloud(str(tmp_path / f"t{suffix}"), cloud, write_ascii=True)
        scan = read_scan(tmp_path / f"t{suffix}")
        np.testing.assert_allclose(scan.xyz, xyz, atol=1e-4)
        np.testing.assert_allclose(scan.intensity, i, rtol=1e-5)


def test_a_calibrated_reflectivity_is_taken_before_a_raw_intensity(tmp_path):
    # ouster_ros publishes "intensity" (photon counts, falling with range^2) beside "reflectivity" (calibrated)
    rows = "\n".join(f"{x} 0 0 {1e4 / x**2} {r} 3" for x, r in ((2.0, 40), (20.0, 50)))
    header = "FIELDS x y z intensity Reflectivity ambient\nSIZE 4 4 4 4 2 2\nTYPE F F F F U U\nCOUNT 1 1 1 1 1 1\nPOINTS 2\nDATA ascii\n"
    (tmp_path / "ouster.pcd").write_text(header + rows + "\n")
    np.testing.assert_array_equal(read_scan(tmp_path / "ouster.pcd").intensity, [40, 50])
    (tmp_path / "plain.pcd").write_text(header.replace(" Reflectivity", " ring") + rows + "\n")
    np.testing.assert_allclose(read_scan(tmp_path / "plain.pcd").intensity, [2500, 25])  # the only one there


def test_point_file_headers_are_checked_against_the_file_size(tmp_path):
    # a 230-byte PLY claiming 1e8 vertices, and a PCD claiming more points than it holds: at once, named
    bomb = tmp_path / "bomb.ply"
    bomb.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 100000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n" + b"\0" * 100
    )
    with pytest.raises(ScanError, match=r"bomb\.ply: header says 100000000 vertices \(1200000000 bytes\), the file holds 8"):
        read_scan(bomb)
    short = tmp_path / "short.pcd"
    short.write_bytes(b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 10\nHEIGHT 1\nPOINTS 10\nDATA binary\n" + b"\0" * 24)
    with pytest.raises(ScanError, match=r"short\.pcd: header says 10 points \(120 bytes\), the file holds 2"):
        read_scan(short)
    compressed = tmp_path / "c.pcd"
    compressed.write_bytes(b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n\0\0\0\0")
    with pytest.raises(ScanError, match=r"c\.pcd: PCD 'binary_compressed' is not supported"):
        read_scan(compressed)
    for name, text in (("nohead.ply", b"ply\nformat ascii 1.0\n"), ("noxyz.pcd", b"FIELDS a\nSIZE 4\nTYPE F\nPOINTS 1\nDATA binary\n\0\0\0\0")):
        (tmp_path / name).write_bytes(text)
        with pytest.raises(ScanError, match=name.replace(".", r"\.")):
            read_scan(tmp_path / name)


@pytest.mark.parametrize("voxel", [0.2, 1.0])
def test_voxel_means_equal_open3d(rng, voxel):
    # the voxel grid against Open3D's voxel_down_sample (an independent implementation): the same voxels,
    # positions and averaged values; only the order differs (ours: sorted by voxel, x fastest)
    from snowlo.runtime.voxels import voxel_downsample

    xyz, i = _cloud(rng, 20000)
    ours, ours_i = voxel_downsample(xyz, voxel, i)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    cloud.colors = o3d.utility.Vector3dVector(np.repeat(i[:, None].astype(np.float64) / 255, 3, axis=1))
    ref = cloud.voxel_down_sample(voxel)
    ref_xyz, ref_i = np.asarray(ref.points), np.asarray(ref.colors)[:, 0] * 255
    assert len(ours) == len(ref_xyz)
    a, b = np.lexsort(ours.T[::-1]), np.lexsort(ref_xyz.T[::-1])
    np.testing.assert_allclose(ours[a], ref_xyz[b], atol=1e-9)
    np.testing.assert_allclose(ours_i[a], ref_i[b], atol=1e-6)
    assert np.array_equal(voxel_downsample(xyz, voxel, i)[0], ours)  # deterministic
    again, none = voxel_downsample(xyz.astype(np.float64), voxel)  # float64 in: the same means; no values, none out
    assert np.array_equal(again, ours) and none is None


def test_voxel_means_are_sorted_by_voxel_and_summed_in_point_order(rng):
    """Against a literal dictionary of voxels: each mean is the sum of its points in their order over their
    count (the same float64 numbers to the bit), the voxels ordered by key, x fastest."""
    from snowlo.runtime.voxels import voxel_downsample

    xyz = (rng.normal(size=(3000, 3)) * [8.0, 5.0, 1.0]).astype(np.float32)
    xyz = np.concatenate([xyz, xyz[:500] + 0.01])  # many voxels with several points, not next to each other
    voxel = 0.7
    origin = xyz.astype(np.float64).min(axis=0) - 0.5 * voxel
    cells = np.floor((xyz.astype(np.float64) - origin) / voxel).astype(np.int64)
    extent = cells.max(axis=0) + 1
    sums: dict[int, list] = {}
    for p, c in zip(xyz.astype(np.float64), cells, strict=True):
        key = int(c[0] + extent[0] * (c[1] + extent[1] * c[2]))
        entry = sums.setdefault(key, [np.zeros(3), 0])
        entry[0] = entry[0] + p
        entry[1] += 1
    literal = np.array([sums[k][0] / sums[k][1] for k in sorted(sums)])
    assert np.array_equal(voxel_downsample(xyz, voxel)[0], literal)


def test_preprocess_drops_nan_and_inf_points_and_keeps_the_rest(rng):
    xyz, i = _cloud(rng)
    bad = xyz.copy()
    bad[[3, 50, 700]] = [[np.nan, 0, 0], [0, np.inf, 0], [0, 0, -np.inf]]
    intensity = i.copy()
    intensity[900] = np.nan
    clean = np.ones(len(xyz), bool)
    clean[[3, 50, 700, 900]] = False
    got, want = preprocess(Scan(bad, intensity), 4096), preprocess(Scan(xyz[clean], i[clean]), 4096)
    np.testing.assert_array_equal(got.xyz, want.xyz)
    np.testing.assert_array_equal(got.normals, want.normals)


def test_a_feature_poor_scan_keeps_its_ground_instead_of_failing(rng):
    """An open field: the ground and three posts within the crop, under 256 voxels off the ground. The
    frame keeps the ground (flagged) rather than end the sequence; with nothing at all it still fails."""
    ground = np.c_[rng.uniform(-25, 25, (60000, 2)), np.full(60000, -1.7) + rng.normal(0, 0.01, 60000)]
    posts = np.concatenate([np.c_[np.full(300, x), np.full(300, 4.0), rng.uniform(-1.7, 1.0, 300)] for x in (3.0, 9.0, 15.0)])
    xyz = np.concatenate([ground, posts]).astype(np.float32)
    scan = Scan(xyz, np.full(len(xyz), 0.5, np.float32), name="field")
    out = preprocess(scan, 4096)
    assert out.ground_kept and out.xyz.shape == (4096, 3)
    assert (np.abs(out.xyz[:, 2] + 1.7) < 0.1).mean() > 0.9  # mostly ground points now
    street = preprocess(Scan(*_cloud(rng)), 4096)
    assert not street.ground_kept  # a scan with enough off the ground is preprocessed as the paper does
    with pytest.raises(PreprocessError, match=r"dot: only \d+ voxels within 30 m, ground included \(need >= 256"):
        preprocess(Scan(xyz[:40], np.full(40, 0.5, np.float32), name="dot"), 4096)


def test_folder_natural_order_and_empty_folder(tmp_path):
    for name in ("10.bin", "2.bin", "1.bin", "notes.txt"):
        (tmp_path / name).write_bytes(b"\0" * 16)
    assert [p.name for p in list_scans(tmp_path)] == ["1.bin", "2.bin", "10.bin"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ScanError, match="empty: no scans found"):
        list_scans(empty)


def test_preprocess_follows_the_paper(rng):
    xyz, i = _cloud(rng)
    far = np.c_[rng.uniform(31, 40, (500, 1)), np.zeros((500, 1)), np.ones((500, 1))].astype(np.float32)
    scan = Scan(np.r_[xyz, far], np.r_[i, np.full(500, 50, np.float32)])
    out = preprocess(scan, 4096)
    assert out.xyz.shape == (4096, 3) and out.xyz.dtype == np.float32 and out.normals.shape == (4096, 3)
    assert np.linalg.norm(out.xyz, axis=1).max() <= 30.0 + 0.2  # cropped (voxel centres may move a little)
    a, b, c, d = out.ground_plane
    assert c > 0.99 and d == pytest.approx(1.7, abs=0.1)  # the scene's ground z = -1.7 + 0.02 x
    assert (np.abs(out.xyz @ out.ground_plane[:3] + d) >= 0.5 - 0.2).all()  # ground band removed
    np.testing.assert_allclose(np.linalg.norm(out.normals, axis=1), 1.0, atol=1e-5)
    assert (np.einsum("ij,ij->i", out.normals, -out.xyz) >= 0).all()  # facing the sensor
    # facades y = +8 have normals close to -y (towards the sensor at the origin)
    facade = np.abs(out.xyz[:, 1] - 8.0) < 0.1
    assert facade.sum() > 20 and np.median(out.normals[facade, 1]) < -0.95
    again = preprocess(scan, 4096)
    np.testing.assert_array_equal(out.xyz, again.xyz)  # deterministic
    np.testing.assert_array_equal(out.normals, again.normals)
    # the normals' kd-tree built on another thread (as Odometry.prepare_timed builds it): the same frame
    with ThreadPoolExecutor(max_workers=1) as beside:
        threaded = preprocess(scan, 4096, PreprocessConfig(), beside.submit(raw_normal_tree, scan, PreprocessConfig()))
    np.testing.assert_array_equal(out.xyz, threaded.xyz)
    np.testing.assert_array_equal(out.normals, threaded.normals)
    assert raw_normal_tree(scan, PreprocessConfig(normal_source="voxels")) is None  # voxel normals need no raw tree


def test_preprocess_fills_up_small_scans_and_rejects_empty_ones(rng):
    xyz, i = _cloud(rng, 4000)
    out = preprocess(Scan(xyz, i), 8192)
    assert out.padded > 0 and out.xyz.shape == (8192, 3)
    with pytest.raises(PreprocessError, match="frame7: the scan has no finite points"):
        preprocess(Scan(np.full((10, 3), np.nan, np.float32), None, name="frame7"), 8192)
    with pytest.raises(PreprocessError, match="tiny: only"):
        preprocess(Scan(xyz[::80], i[::80], name="tiny"), 8192, PreprocessConfig())


def test_no_return_markers_and_the_vehicle_itself_change_nothing(rng):
    # organised clouds mark a missing return as (0, 0, 0), and a roof-mounted sensor sees the roof within
    # ~1 m: both move with the sensor; the network's frame and the refinement cloud are as without them
    from snowlo.runtime.refine import Refinement, refinement_cloud

    xyz, i = _cloud(rng)
    angle = rng.uniform(0, 2 * np.pi, 3000)
    roof = np.c_[0.9 * np.cos(angle), 0.9 * np.sin(angle), np.full(3000, -0.3)].astype(np.float32)
    clutter = np.r_[xyz, np.zeros((20000, 3), np.float32), roof]
    for intensity, clutter_i in ((i, np.r_[i, np.full(20000, 3.0, np.float32), np.full(3000, 40.0, np.float32)]), (None, None)):
        clean, cluttered = preprocess(Scan(xyz, intensity), 8192), preprocess(Scan(clutter, clutter_i), 8192)
        for field in ("xyz", "normals", "intensity", "ground_plane"):
            np.testing.assert_array_equal(getattr(clean, field), getattr(cluttered, field))
        a, b = refinement_cloud(xyz, intensity, Refinement(), 0.01), refinement_cloud(clutter, clutter_i, Refinement(), 0.01)
        np.testing.assert_array_equal(a.xyz, b.xyz)
        np.testing.assert_array_equal(a.normals, b.normals)
    kept = preprocess(Scan(clutter, None), 8192, PreprocessConfig(min_range=0.0))  # the crop off: they take places
    assert (np.linalg.norm(kept.xyz, axis=1) < 1.0).sum() > 0
    with pytest.raises(PreprocessError, match="zeros: the scan has no finite points beyond 1 m"):
        preprocess(Scan(np.zeros((100, 3), np.float32), None, name="zeros"), 8192)


def test_pose_files_are_strict_kitti_and_tum(tmp_path, rng):
    poses = np.stack([se3(rz=0.1 * k, t=(k, 2 * k, 0.1)) for k in range(5)])
    (tmp_path / "k.txt").write_text(format_kitti(poses))
    for line in (tmp_path / "k.txt").read_text().splitlines():
        assert len(line.split()) == 12 and all(float(v) == float(v) for v in line.split())
    np.testing.assert_allclose(read_poses(tmp_path / "k.txt"), poses, atol=1e-8)
    (tmp_path / "t.txt").write_text(format_tum(poses, np.arange(5) / 10))
    rows = [line.split() for line in (tmp_path / "t.txt").read_text().splitlines()]
    assert all(len(r) == 8 for r in rows) and [float(r[0]) for r in rows] == [0.0, 0.1, 0.2, 0.3, 0.4]
    q = np.array([float(v) for v in rows[1][4:]])
    assert np.linalg.norm(q) == pytest.approx(1.0) and q[2] == pytest.approx(np.sin(0.05), abs=1e-9)  # qz of yaw 0.1
    np.testing.assert_allclose(read_poses(tmp_path / "t.txt"), poses, atol=1e-8)
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(PoseFileError, match=r"bad\.txt: lines have \[3\] numbers"):
        read_poses(tmp_path / "bad.txt")


def test_kitti_layout_with_calib_and_gt_count_check(tmp_path, rng):
    root = tmp_path / "dataset"
    seq = root / "sequences" / "07"
    (seq / "velodyne").mkdir(parents=True)
    for k in range(3):
        np.zeros((4, 4), np.float32).tofile(seq / "velodyne" / f"{k:06d}.bin")
    (seq / "times.txt").write_text("0.0\n0.1\n0.2\n")
    tr = se3(rx=-np.pi / 2, rz=-np.pi / 2, t=(0.27, -0.08, -0.06))
    (seq / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(f"{v:.12g}" for v in tr[:3].reshape(-1)) + "\n")
    (root / "poses").mkdir()
    lidar = np.stack([se3(rz=0.05 * k, t=(k, 0, 0)) for k in range(3)])
    cam = tr @ lidar @ np.linalg.inv(tr)
    (root / "poses" / "07.txt").write_text(format_kitti(cam))
    s = open_sequence(seq)
    assert s.name == "07" and s.gt_file == root / "poses" / "07.txt" and s.timestamp_source == "times.txt"
    np.testing.assert_allclose(s.calib_tr, tr, atol=1e-9)
    np.testing.assert_allclose(s.to_gt_frame(lidar), cam, atol=1e-9)  # LiDAR estimates -> camera-0 frame
    (root / "poses" / "07.txt").write_text(format_kitti(cam[:2]))
    with pytest.raises(DatasetError, match=r"07\.txt: 2 ground-truth poses for 3 scans"):
        open_sequence(seq)


def test_masked_points_are_dropped_before_voxelisation(rng):
    """Snow-like points (isolated, intensity 0..2 of 255) would each keep a voxel of their own; with the
    model's mask on they are dropped first, so none of the N0 points is one of them."""
    from snowlo.runtime.config import ModelConfig

    xyz, i = _cloud(rng)
    flakes = rng.normal(size=(3000, 3))
    flakes = (flakes / np.linalg.norm(flakes, axis=1, keepdims=True) * rng.uniform(4, 11, (3000, 1))).astype(np.float32)
    flakes[:, 2] = np.abs(flakes[:, 2])  # above the ground
    scan = Scan(np.r_[xyz, flakes], np.r_[i, rng.uniform(0, 2, 3000).astype(np.float32)])
    alone = {"isolated_radius": None}  # the mask's drop by itself (the isolated-voxel filter would take most flakes too)
    kept = preprocess(scan, 4096, PreprocessConfig.for_model(ModelConfig(), **alone))
    plain = preprocess(scan, 4096, PreprocessConfig.for_model(ModelConfig(use_mask=False), **alone))
    tau = 0.01 * 255
    assert kept.intensity.min() >= tau * 0.99  # voxel averages of kept points only
    assert (plain.intensity < tau).mean() > 0.1  # kept without the drop: far more than their 5 % of the raw cloud
    assert PreprocessConfig.for_model(ModelConfig(use_mask=False)).drop_below_mask is None


def test_flakes_bright_enough_to_pass_the_mask_are_dropped_as_isolated_voxels(rng):
    """The few flakes the mask lets through (WADS: ~2 %) stand alone in the air: the isolated-voxel
    filter drops them and keeps the surfaces, whose voxels all have neighbours."""
    from snowlo.runtime.config import ModelConfig

    xyz, i = _cloud(rng)
    flakes = rng.normal(size=(300, 3))
    flakes = (flakes / np.linalg.norm(flakes, axis=1, keepdims=True) * rng.uniform(4, 11, (300, 1))).astype(np.float32)
    flakes[:, 2] = np.abs(flakes[:, 2]) + 1.0  # in the air above the ground band
    bright = np.full(300, 200.0, np.float32)  # far above the mask's threshold
    scan = Scan(np.r_[xyz, flakes], np.r_[i, bright])
    cfg = PreprocessConfig.for_model(ModelConfig())
    filtered = preprocess(scan, 4096, cfg)
    unfiltered = preprocess(scan, 4096, dataclasses.replace(cfg, isolated_radius=None))
    from scipy.spatial import cKDTree

    def flake_points(pre):  # N0 points that sit on a flake (a voxel of its own: its mean is the flake)
        return int((cKDTree(flakes).query(pre.xyz)[0] < 1e-3).sum())

    assert flake_points(unfiltered) > 50 and flake_points(filtered) <= 3  # (N0 is a random subset of the voxels)
    scene = cKDTree(xyz)
    assert (scene.query(filtered.xyz)[0] < 0.3).mean() > 0.99  # what is left is the scene


def test_normals_at_kept_points_equal_open3d_hybrid_normals(rng):
    # our normals (pykdtree neighbourhoods + Jacobi eigenvectors, only at the query points) against
    # Open3D's estimate_normals with the same hybrid search over the whole cloud, at points of it
    from snowlo.runtime.normals import estimate_normals_at

    xyz, _ = _cloud(rng, 20000)
    xyz += rng.normal(0, 0.01, xyz.shape).astype(np.float32)  # no exactly planar neighbourhoods (ties in the eigenvalues)
    at = rng.choice(len(xyz), 2000, replace=False)
    ours = estimate_normals_at(xyz, xyz[at], 4.0, 50)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4.0, max_nn=50))
    ref = np.asarray(cloud.normals)[at]
    agreement = np.abs(np.einsum("ij,ij->i", ours, ref))  # Open3D leaves the sign open; ours faces the sensor
    assert np.median(agreement) > 1 - 1e-6 and np.mean(agreement > 1 - 1e-3) > 0.99
    assert (np.einsum("ij,ij->i", ours, -xyz[at]) >= 0).all()


def test_smallest_eigenvector_against_lapack(rng):
    from snowlo.runtime._kernels import smallest_eigenvector

    for spread in ([5, 3, 0.01], [10, 0.1, 0.1], [1e3, 1e3, 1], [1, 2, 3]):
        for _ in range(200):
            x = rng.normal(size=(30, 3)) * spread @ np.linalg.qr(rng.normal(size=(3, 3)))[0].T + rng.normal(size=3) * 100
            cov = np.cov(x.T)
            values, vectors = np.linalg.eigh(cov)
            got = np.zeros(3)
            smallest_eigenvector(cov.copy(), got)
            assert abs(np.linalg.norm(got) - 1) < 1e-12
            assert got @ cov @ got == pytest.approx(values[0], abs=1e-9 * values[2])  # the smallest eigenvalue's
            if values[1] - values[0] > 0.1 * values[1]:  # a well-defined direction: the same one
                assert abs(got @ vectors[:, 0]) > 1 - 1e-9
