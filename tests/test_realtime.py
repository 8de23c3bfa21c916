"""``snowlo run --realtime``: the replay clock, scans passed over with interpolated poses, the guard across a gap."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from snowlo.runtime.errors import UsageError
from snowlo.runtime.motion_guard import MotionLimits
from snowlo.runtime.poses import step_power
from snowlo.runtime.realtime import ReplayClock, latency_summary
from snowlo.runtime.steps import StepPostprocess
from snowlo.sim.simulator import SimConfig, write_sequence

from .conftest import run_cli as run


def transform(rotvec, translation) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = Rotation.from_rotvec(rotvec).as_matrix(), translation
    return t


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return write_sequence(tmp_path_factory.mktemp("realtime") / "drive", SimConfig(frames=10, snow="none", seed=31))


def test_the_clock_delivers_each_scan_at_its_stamp_and_the_loop_takes_the_newest():
    clock = ReplayClock(np.arange(10) * 0.1, speed=2.0)  # a scan every 50 ms
    clock._t0 = time.perf_counter() - 0.180  # 180 ms into the replay: scans 0..3 delivered (at 0, 50, 100, 150 ms)
    assert clock.newest() == 3
    assert clock.next_position(0) == 3  # 1 and 2 are passed over
    assert clock.next_position(5) == 6  # nothing newer than 3 yet: it waits for the next one
    assert time.perf_counter() - clock.delivered_at(6) >= 0
    for bad in (0.0, -1.0, float("nan"), 1000.0):
        with pytest.raises(UsageError, match="--realtime-speed"):
            ReplayClock(np.arange(3) * 0.1, bad)
    with pytest.raises(UsageError, match="backwards"):
        ReplayClock(np.array([0.0, 0.2, 0.1]))
    summary = latency_summary([10.0, 30.0, 20.0, 100.0], processed=4, delivered=10)
    assert summary["realtime_factor"] == 0.4 and summary["latency_ms"]["max"] == 100.0 and summary["latency_ms"]["p50"] == 25.0


def test_a_step_across_coasted_scans_is_judged_as_its_mean_per_interval():
    # the vehicle turns steadily harder: the previous interval's motion, then a pair over three intervals. The guard
    # holds the pair's mean per interval against the previous motion, with the change limits widened for the gap
    before = transform([0, 0, np.radians(1.0)], [1.0, 0.0, 0.0])
    per_interval = transform([0, 0, np.radians(2.0)], [1.05, 0.02, 0.0])  # 1 deg more yaw per interval
    np.testing.assert_allclose(step_power(np.linalg.matrix_power(per_interval, 3), 1 / 3), per_interval, atol=1e-12)
    np.testing.assert_allclose(np.linalg.matrix_power(step_power(per_interval, 0.5), 2), per_interval, atol=1e-12)
    limits = MotionLimits(max_rotation_change_deg=0.6, max_translation_change_m=0.05, confirmed_reference="never")
    post = StepPostprocess(None, limits)
    post(before, None, None)
    coasted = before @ before
    record = post(np.linalg.matrix_power(per_interval, 3), None, None, coasted=coasted, gap=3)
    assert record.replaced is None  # 1 deg over 0.6 deg x (3 + 1) / 2
    np.testing.assert_allclose(record.motion, per_interval, atol=1e-12)
    np.testing.assert_allclose(coasted @ record.step, np.linalg.matrix_power(per_interval, 3), atol=1e-12)  # the pose the pair found
    adjacent = StepPostprocess(None, limits)
    adjacent(before, None, None)
    assert "change" in adjacent(per_interval, None, None).replaced  # the same change in one interval is not
    far = StepPostprocess(None, limits)
    far(before, None, None)
    wrong = far(np.linalg.matrix_power(transform([0, 0, np.radians(4.0)], [1.0, 0.0, 0.0]), 3), None, None, coasted=coasted, gap=3)
    assert wrong.replaced.startswith("rotation change") and np.allclose(coasted @ wrong.step, np.linalg.matrix_power(before, 3))


def test_realtime_passes_over_what_it_cannot_keep_up_with_and_interpolates_those_poses(drive, exported_small, tmp_path):
    from snowlo.runtime.options import DeploymentOptions
    from snowlo.runtime.pipeline import RunOptions, run_sequence
    from snowlo.runtime.sources import open_sequence

    _, model_dir = exported_small
    fast = RunOptions(realtime=True, realtime_speed=5.0)  # a scan every 20 ms: no frame here keeps up with that
    result = run_sequence(model_dir, drive, tmp_path / "runs", DeploymentOptions(), fast)
    passed, processed = result.passed_scans, sorted(set(range(10)) - set(result.passed_scans))
    assert len(result.poses) == 10 and passed and processed[0] == 0 and processed[-1] == 9
    stamps = open_sequence(drive).stamps(np.arange(10))
    for scan in passed:  # between the processed poses around it, by its stamp: position linear, rotation slerped
        a, b = max(p for p in processed if p < scan), min(p for p in processed if p > scan)
        f = (stamps[scan] - stamps[a]) / (stamps[b] - stamps[a])
        pa, pb = result.poses[a], result.poses[b]
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([pa[:3, :3], pb[:3, :3]])))
        np.testing.assert_allclose(result.poses[scan][:3, 3], (1 - f) * pa[:3, 3] + f * pb[:3, 3], atol=1e-9)
        np.testing.assert_allclose(result.poses[scan][:3, :3], slerp([f]).as_matrix()[0], atol=1e-9)
    summary = result.summary()["realtime"]
    assert summary["processed"] == len(processed) and summary["delivered"] == 10 and summary["passed_scans"] == passed
    latency = summary["latency_ms"]
    assert 0 < latency["p50"] <= latency["p95"] <= latency["max"] and len(result.latency_ms) == len(processed)
    meta = json.loads((result.run_dir / "metadata.json").read_text())
    assert meta["realtime"]["passed_scans"] == passed
    # every processed step after the first was refined, and the run says from which start each kept step came
    assert sum(result.starts_won.values()) == len(processed) - 1 and meta["refinement_starts_won"] == result.starts_won
    assert set(result.starts_won) <= {"network", "prior", "network, coarse pass", "prior, coarse pass"}
    assert len((result.run_dir / "poses_tum.txt").read_text().splitlines()) == 10
    shown = run("run", str(model_dir), str(drive), "--out", str(tmp_path / "cli"), "--realtime", "--realtime-speed", "50")
    assert shown.returncode == 0 and "real-time factor" in shown.stdout and "passed over:" in shown.stdout


def test_bad_realtime_options_get_one_line_and_exit_2(drive, exported_small, tmp_path):
    _, model_dir = exported_small
    alone = run("run", str(model_dir), str(drive), "--out", str(tmp_path / "a"), "--realtime-speed", "2")
    assert alone.returncode == 2 and "only with --realtime" in alone.stderr
    zero = run("run", str(model_dir), str(drive), "--out", str(tmp_path / "b"), "--realtime", "--realtime-speed", "0")
    assert zero.returncode == 2 and "--realtime-speed 0" in zero.stderr and "Traceback" not in zero.stderr
    assert not (tmp_path / "b").exists() or not any((tmp_path / "b").iterdir())
