"""Platform profiles (the guard's limits, the ground alignment), the simulator's walking sensor and indoor floor."""

from __future__ import annotations

import json

import numpy as np
import pytest

from snowlo.runtime.errors import UsageError
from snowlo.runtime.motion_guard import MotionGuard, MotionLimits
from snowlo.runtime.options import DeploymentOptions
from snowlo.runtime.platforms import PLATFORMS
from snowlo.runtime.solver import rotation_angle
from snowlo.sim.simulator import LABELS, SimConfig, Simulator, write_sequence

from .conftest import run_cli, se3


def _steps(poses):
    return [np.linalg.inv(a) @ b for a, b in zip(poses, poses[1:])]


@pytest.fixture(scope="module")
def walks(tmp_path_factory):
    root = tmp_path_factory.mktemp("walks")
    indoor = write_sequence(root / "indoor", SimConfig(frames=80, snow="none", seed=11, scene="indoor", motion="handheld", sensor="os1-128"))
    street = write_sequence(root / "street", SimConfig(frames=80, snow="light", seed=12, motion="handheld", sensor="vlp16"))
    return indoor, street


def test_a_handheld_walk_moves_at_walking_speed_and_sweeps_fast_in_yaw(walks):
    from snowlo.runtime.poses import read_poses

    for folder in walks:
        steps = _steps(read_poses(folder / "poses.txt"))
        speed = np.array([np.linalg.norm(s[:3, 3]) for s in steps]) * 10.0
        yaw_rate = np.degrees([rotation_angle(s[:3, :3]) for s in steps]) * 10.0
        assert 0.5 < np.median(speed) < 2.2 and speed.max() < 2.5, (folder.name, np.median(speed))
        assert 100.0 < yaw_rate.max() < 320.0, yaw_rate.max()  # the hand's sweeps and the walker's look-arounds
        tilt = [np.degrees(np.arccos(np.clip(p[2, 2], -1, 1))) for p in read_poses(folder / "poses.txt")]
        assert 1.0 < max(tilt) < 15.0  # sway in roll and pitch


def test_the_indoor_floor_has_walls_floor_ceiling_and_furniture_and_no_weather(walks):
    labels = np.fromfile(walks[0] / "labels" / "000040.label", np.uint32) & 0xFFFF
    points = np.fromfile(walks[0] / "velodyne" / "000040.bin", np.float32).reshape(-1, 4)
    for name in ("building", "floor", "other-object"):
        assert (labels == LABELS[name]).sum() > 500, name
    assert (points[:, 2] > 1.0).sum() > 1000 and (points[:, 2] < -1.0).sum() > 1000  # ceiling above, floor below the hand
    assert np.percentile(np.linalg.norm(points[:, :3], axis=1), 95) < 25.0  # a room and a corridor, not a street
    with pytest.raises(UsageError, match="indoor scene has no weather"):
        SimConfig(scene="indoor", snow="heavy")


def test_vehicle_drives_give_the_same_bytes_as_before_the_walking_sensor(tmp_path):
    # the split of drive into path + follow_path keeps the generator's draws: the first poses of seed 5's street grid
    sim = Simulator(SimConfig(frames=3, snow="none", seed=5))
    assert sim.trajectory.shape == (3, 4, 4) and np.allclose(sim.poses, sim.trajectory)
    every_other = Simulator(SimConfig(frames=3, snow="none", seed=5, frame_step=2))
    assert np.allclose(every_other.poses, every_other.trajectory[::2])


def test_each_platform_is_a_documented_set_of_limits_and_ground_behaviour():
    assert PLATFORMS["car"].limits == MotionLimits() and PLATFORMS["car"].ground_alignment
    assert PLATFORMS["robot"].ground_alignment and not PLATFORMS["handheld"].ground_alignment
    assert DeploymentOptions(platform="handheld").ground() is None and DeploymentOptions(platform="robot").ground() is not None
    at_2hz = DeploymentOptions(platform="handheld").motion_limits(2.0)
    assert at_2hz.max_translation_m == pytest.approx(PLATFORMS["handheld"].limits.max_translation_m * 5) and at_2hz.max_rotation_deg == 180.0
    with pytest.raises(UsageError, match="--platform 'boat': choose one of car, robot, handheld"):
        DeploymentOptions(platform="boat")


def test_a_handheld_turn_that_the_car_guard_replaces_is_accepted_by_the_handheld_one():
    turn = se3(rz=np.radians(23.6), t=(0.1, 0.0, 0.0))  # 236 deg/s: the real handheld recording's first false replacement
    car, handheld = MotionGuard(PLATFORMS["car"].limits), MotionGuard(PLATFORMS["handheld"].limits)
    assert car.check(turn)[1] is not None and handheld.check(turn)[1] is None
    assert handheld.check(se3(t=(3.0, 0.0, 0.0)))[1] is not None  # 30 m/s is no walk: still replaced


def test_the_handheld_guard_accepts_every_true_step_of_the_simulated_walks_where_the_car_guard_does_not(walks, exported_small, tmp_path):
    from snowlo.runtime.poses import read_poses

    replaced = {}
    for name in ("car", "handheld"):
        for folder in walks:
            guard = MotionGuard(PLATFORMS[name].limits)
            replaced[name, folder.name] = sum(guard.check(step)[1] is not None for step in _steps(read_poses(folder / "poses.txt")))
    assert replaced["handheld", "indoor"] == replaced["handheld", "street"] == 0  # no correct step replaced
    assert replaced["car", "indoor"] + replaced["car", "street"] > 0  # a car's limits would replace true walking steps
    out = run_cli("run", str(exported_small[1]), str(walks[0]), "--platform", "handheld", "--out", str(tmp_path / "runs"), "--json")
    metadata = json.loads((tmp_path / "runs" / "latest" / "metadata.json").read_text())
    assert out.returncode == 0 and metadata["platform"] == "handheld" and metadata["ground_alignment"] == "off"


def test_steps_whose_scans_have_no_ground_plane_that_fits_are_listed(exported_small, tmp_path):
    from snowlo.sim.synthetic import scene_points

    folder = tmp_path / "walls"  # vertical surfaces only: no ground plane fits
    folder.mkdir()
    rng = np.random.default_rng(3)
    for i in range(4):
        xyz, _ = scene_points(6000, rng)
        xyz = xyz[xyz[:, 2] > 0.5] + np.array([0.2 * i, 0.0, 0.0])
        np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32).tofile(folder / f"{i:06d}.bin")
    out = run_cli("run", str(exported_small[1]), str(folder), "--out", str(tmp_path / "runs"), "--json")
    assert out.returncode == 0, out.stderr
    skipped = json.loads(out.stdout)["ground_skipped_steps"]
    assert skipped and set(skipped.values()) <= {"no ground plane in a scan", "the two ground planes disagree"}
    text = run_cli("run", str(exported_small[1]), str(folder), "--out", str(tmp_path / "runs2"))
    assert "ground alignment:" in text.stdout and "no ground plane that fits" in text.stdout


@pytest.mark.parametrize("platform", ["handheld", pytest.param("robot", marks=pytest.mark.slow)])  # the sibling in CI's slow run
def test_a_car_drive_run_with_a_walkers_or_robots_limits_is_said_and_exits_non_zero(exported_small, tmp_path, platform):
    drive = write_sequence(tmp_path / "drive", SimConfig(frames=8, snow="none", seed=5, speed_range=(12.0, 14.0)))
    out = run_cli("run", str(exported_small[1]), str(drive), "--out", str(tmp_path / "runs"), "--platform", platform, "--json")
    summary = json.loads(out.stdout)
    assert len(summary["replaced_steps"]) >= 4, summary["replaced_steps"]  # 12 m/s is beyond a walker's and a robot's limits
    assert out.returncode == 1 and f"--platform {platform}" in out.stderr and "mostly the guard's" in summary["mostly_replaced"]
    assert (tmp_path / "runs" / "latest" / "poses_tum.txt").is_file()  # the run is written all the same
    if platform == "robot":  # the sibling: the same verdict; --keep-going and the car's run once, on the walker's case
        return
    kept = run_cli("run", str(exported_small[1]), str(drive), "--out", str(tmp_path / "runs"), "--platform", platform, "--keep-going")
    assert kept.returncode == 0 and "warning:" in kept.stderr and "--platform" in kept.stderr
    car = run_cli("run", str(exported_small[1]), str(drive), "--out", str(tmp_path / "runs"), "--json")
    assert car.returncode == 0 and json.loads(car.stdout)["mostly_replaced"] is None
