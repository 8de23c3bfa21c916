"""The LiDAR simulator: ground truth consistent with the scans, snow statistics, determinism."""

from __future__ import annotations

import hashlib

import numpy as np
import open3d as o3d
import pytest

from snowlo.runtime.solver import rotation_angle
from snowlo.runtime.sources import open_sequence
from snowlo.sim.simulator import ACCUMULATED_SNOW, FALLING_SNOW, SimConfig, Simulator, write_sequence


@pytest.fixture(scope="module")
def clear(tmp_path_factory):
    return write_sequence(tmp_path_factory.mktemp("sim") / "clear", SimConfig(frames=12, snow="none", seed=3))


def test_layout_and_proper_se3_poses(clear):
    seq = open_sequence(clear)
    assert len(seq) == 12 and seq.gt_poses.shape == (12, 4, 4) and seq.times is not None
    np.testing.assert_allclose(seq.gt_poses[0], np.eye(4), atol=1e-12)
    for p in seq.gt_poses:
        r = p[:3, :3]
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_array_equal(p[3], [0, 0, 0, 1])
    labels = np.fromfile(clear / "labels" / "000000.label", dtype=np.uint32)
    assert len(labels) == len(seq.read(0).xyz)
    steps = np.linalg.norm(np.diff(seq.gt_poses[:, :3, 3], axis=0), axis=1)
    assert 0.3 < steps.mean() < 1.2  # 4..11 m/s at 10 Hz


def test_icp_between_clear_frames_recovers_ground_truth_motion(clear):
    seq = open_sequence(clear)

    def cloud(i):
        xyz = seq.read(i).xyz.astype(np.float64)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz[np.linalg.norm(xyz, axis=1) < 50])).voxel_down_sample(0.2)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
        return pcd

    for i in (0, 5, 10):
        truth = np.linalg.inv(seq.gt_poses[i]) @ seq.gt_poses[i + 1]  # maps scan i+1 into scan i
        result = o3d.pipelines.registration.registration_icp(
            cloud(i + 1), cloud(i), 1.0, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPlane()
        )
        est = np.asarray(result.transformation)
        assert np.linalg.norm(est[:3, 3] - truth[:3, 3]) < 0.05, (i, est[:3, 3], truth[:3, 3])
        assert rotation_angle(est[:3, :3].T @ truth[:3, :3]) < np.deg2rad(0.3)


@pytest.mark.parametrize("level,fraction", [("none", 0.0), ("light", 0.015), ("heavy", 0.05)])
def test_snow_statistics_match_the_level(level, fraction):
    sim = Simulator(SimConfig(frames=3, snow=level, seed=1))
    points, labels = sim.scan(1)
    r = np.linalg.norm(points[:, :3], axis=1)
    falling = labels == FALLING_SNOW
    assert falling.mean() == pytest.approx(fraction, abs=0.006)
    scene = labels < 100
    assert np.percentile(points[scene, 3], 5) > 2.0  # scene returns are brighter than snow...
    assert points[:, 3].min() >= 0 and points[:, 3].max() <= 255
    if level == "none":
        assert not (labels == ACCUMULATED_SNOW).any()
        return
    flakes = points[falling, 3]
    assert (flakes == 0).mean() > 0.97 and flakes.max() <= 25.0  # ...which mostly returns 0 (WADS: 99 %)
    near = ((r[falling] >= 4) & (r[falling] <= 11)).mean()
    assert near > 0.6  # dense 4-11 m from the sensor
    per_metre_near = ((r[falling] >= 4) & (r[falling] <= 11)).sum() / 7
    per_metre_far = ((r[falling] > 11) & (r[falling] <= 30)).sum() / 19
    assert per_metre_far < 0.3 * per_metre_near  # and sparser farther out
    accumulated = labels == ACCUMULATED_SNOW
    assert accumulated.any() and 4.0 <= points[accumulated, 3].min() and points[accumulated, 3].max() <= 14.0
    if level == "heavy":  # most of the ground (WADS: 38 % of all returns are accumulated snow)
        assert 0.25 < accumulated.mean() < 0.5
    # retroreflective signs saturate the scale, as in real scans: the paper's tau = 0.01 max(I) then
    # lies above all but a few flakes (WADS: 0.1-2 % of them), which PSM and MPWP are left to judge
    assert points[labels == 81, 3].max() == pytest.approx(255.0) and points[r <= 30, 3].max() == pytest.approx(255.0)
    assert (flakes < 0.01 * points[r <= 30, 3].max()).mean() > 0.97


def test_same_seed_gives_identical_bytes(tmp_path):
    cfg = SimConfig(frames=3, snow="heavy", seed=11)
    a, b = write_sequence(tmp_path / "a", cfg), write_sequence(tmp_path / "b", cfg)
    for name in ("velodyne/000002.bin", "labels/000002.label", "poses.txt", "times.txt", "calib.txt"):
        assert hashlib.sha256((a / name).read_bytes()).digest() == hashlib.sha256((b / name).read_bytes()).digest(), name
    c = write_sequence(tmp_path / "c", SimConfig(frames=3, snow="heavy", seed=12))
    assert (c / "velodyne/000002.bin").read_bytes() != (a / "velodyne/000002.bin").read_bytes()
    with pytest.raises(FileExistsError, match="already exists"):
        write_sequence(a, cfg)


@pytest.mark.parametrize("sensor,beams", [("vlp32", 32), ("vlp16", 16), ("os1-128", 128)])
def test_other_sensors(sensor, beams):
    sim = Simulator(SimConfig(frames=1, snow="none", seed=0, sensor=sensor))
    points, _ = sim.scan(0)
    elevation = np.degrees(np.arcsin(points[:, 2] / np.linalg.norm(points[:, :3], axis=1)))
    lo, hi = sim.sensor.elevations_deg
    assert elevation.min() > lo - 1.0 and elevation.max() < hi + 1.0
    assert sim.sensor.beams == beams and len(points) > 10000


def test_every_nth_scan_keeps_the_scans_labels_poses_and_times_of_those_frames(tmp_path):
    from snowlo.evaluation.report import every_nth

    full = write_sequence(tmp_path / "full", SimConfig(frames=7, snow="light", seed=5))
    thinned = open_sequence(every_nth(full, tmp_path / "thin", 3))
    source = open_sequence(full)
    assert len(thinned) == 3 and thinned.frame_rate_hz == pytest.approx(10 / 3)
    for i, j in enumerate((0, 3, 6)):
        np.testing.assert_array_equal(thinned.read(i).xyz, source.read(j).xyz)
        np.testing.assert_array_equal(thinned.gt_poses[i], source.gt_poses[j])
        assert (tmp_path / "thin" / "labels" / f"{i:06d}.label").read_bytes() == (full / "labels" / f"{j:06d}.label").read_bytes()


def _surface_residual(seq, i: int, perturb: np.ndarray | None = None) -> float:
    """Median point-to-plane distance of scan i+1, moved into scan i by the ground-truth motion (times
    ``perturb``), to scan i's surfaces: the scans and the poses agree when it is at the range noise."""
    from scipy.spatial import cKDTree

    src, tgt = (seq.read(k).xyz.astype(np.float64) for k in (i + 1, i))
    src, tgt = src[np.linalg.norm(src, axis=1) < 40], tgt[np.linalg.norm(tgt, axis=1) < 45]
    motion = np.linalg.inv(seq.gt_poses[i]) @ seq.gt_poses[i + 1]
    motion = motion @ perturb if perturb is not None else motion
    moved = src @ motion[:3, :3].T + motion[:3, 3]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
    dist, j = cKDTree(tgt).query(moved)
    near = dist < 1.0
    return float(np.median(np.abs(np.einsum("ij,ij->i", np.asarray(cloud.normals)[j[near]], moved[near] - tgt[j[near]]))))


@pytest.mark.parametrize(
    "scene,extra",
    [("city", {}), ("rural", {}), ("parking", {}), ("rural", {"sensor_tilt_deg": 4.0, "sensor_height": 2.5}), ("city", {"frame_step": 3})],
)
def test_every_scene_family_has_scans_that_agree_with_its_poses(tmp_path, scene, extra):
    from snowlo.sim.synthetic import se3

    seq = open_sequence(write_sequence(tmp_path / scene, SimConfig(frames=6, snow="none", seed=2, scene=scene, **extra)))
    for i in (0, 4):
        at_truth = _surface_residual(seq, i)
        assert at_truth < 0.015, (scene, i, at_truth)  # the range noise is 2 cm (1 sigma)
        off = _surface_residual(seq, i, se3(0.0, 0.0, 0.01, (0.0, 0.3, 0.05)))  # 0.3 m and 0.6 deg off
        assert off > 3 * at_truth, (scene, i, at_truth, off)


def test_scene_families_have_their_own_ground_and_motion():
    from snowlo.sim.simulator import LABELS

    rural = Simulator(SimConfig(frames=200, snow="heavy", seed=5, scene="rural"))
    _, labels = rural.scan(100)
    assert {LABELS["terrain"], LABELS["road"], ACCUMULATED_SNOW} <= set(np.unique(labels).tolist())
    heights = rural.poses[:, 2, 3]
    assert np.ptp(heights) > 0.5  # slopes and rolling ground: the vehicle climbs and descends
    pitch = np.degrees(np.arcsin(-rural.poses[:, 2, 0]))
    assert np.abs(pitch).max() > 0.5  # and pitches with the road
    speed = np.linalg.norm(np.diff(rural.poses[:, :3, 3], axis=0), axis=1) / 0.1
    assert 11.0 < speed.mean() < 26.0  # country-road speeds
    lot = Simulator(SimConfig(frames=20, snow="none", seed=5, scene="parking"))
    _, labels = lot.scan(10)
    assert {LABELS["parking"], LABELS["car"]} <= set(np.unique(labels).tolist())
    assert np.ptp(lot.poses[:, 2, 3]) < 0.01  # a flat lot


def test_frame_step_keeps_every_kth_pose_of_the_drive_and_its_times(tmp_path):
    every = Simulator(SimConfig(frames=30, snow="none", seed=6))
    third = SimConfig(frames=10, snow="none", seed=6, frame_step=3)
    np.testing.assert_allclose(Simulator(third).poses, every.poses[::3], atol=1e-12)
    seq = write_sequence(tmp_path / "third", third)
    np.testing.assert_allclose(np.loadtxt(seq / "times.txt"), 0.3 * np.arange(10), atol=1e-9)


def test_intensity_scale_and_sensor_height():
    from snowlo.runtime.ground import fit_ground

    velodyne, _ = Simulator(SimConfig(frames=2, snow="light", seed=7)).scan(1)
    kitti, _ = Simulator(SimConfig(frames=2, snow="light", seed=7, intensity_scale=1.0)).scan(1)
    np.testing.assert_array_equal(kitti[:, :3], velodyne[:, :3])
    np.testing.assert_allclose(kitti[:, 3], velodyne[:, 3] / 255.0, rtol=1e-6)
    assert kitti[:, 3].max() <= 1.0
    high, _ = Simulator(SimConfig(frames=2, snow="none", seed=7, sensor_height=2.6)).scan(1)
    assert fit_ground(high[:, :3])[3] == pytest.approx(2.6, abs=0.05)  # the road 2.6 m below the sensor


def test_a_drive_with_a_lateral_limit_slows_for_its_corners_and_one_without_does_not():
    from snowlo.sim.config import SimConfig
    from snowlo.sim.drives import city_path, follow_path

    def lateral_and_speed(limit):
        cfg = SimConfig(frames=150, snow="none", seed=5, speed_range=(15.0, 25.0), max_lateral_accel=limit)
        rng = np.random.default_rng(5)
        poses = follow_path(cfg, rng, city_path(cfg, rng))
        yaw_rate = np.abs(np.diff(np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0])))) / 0.1
        speed = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1) / 0.1
        return (speed * yaw_rate).max(), speed.min()

    fast_lateral, fast_slowest = lateral_and_speed(None)
    careful_lateral, careful_slowest = lateral_and_speed(4.0)
    assert fast_lateral > 20.0 and fast_slowest > 14.0  # the old drives: tight corners at full speed
    assert careful_lateral < 4.0 * 1.3 and careful_slowest < 8.0  # the yaw is sampled at 10 Hz: a little over the limit
